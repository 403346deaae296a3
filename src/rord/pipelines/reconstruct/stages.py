"""The stages of one ``reconstruct`` call (``Run``)."""

from __future__ import annotations

import shutil
import sys
import time
from pathlib import Path

from rord.conf import merge_conf
from rord.errors import RordError
from rord.io.h5store import match_counts
from rord.io.images import identical_files, list_images
from rord.io.pairs import read_pairs, write_pairs
from rord.pipelines import colmap
from rord.pipelines.cluster import check_scheduler
from rord.pipelines.colmap import sift as colmap_sift
from rord.pipelines.pairs import (
    connected_groups,
    exhaustive,
    graph_problems,
    pair_graph,
    sequential,
)
from rord.pipelines.reconstruct.mapping import map_attempts, mapper_for
from rord.pipelines.reconstruct.options import (
    LEARNED_STAGES,
    OUTPUTS,
    PAIR_MODES,
    SIFT_STAGES,
    pipeline,
    resolve_device,
)
from rord.pipelines.reconstruct.state import RunState, settings
from rord.pipelines.retrieval import (
    collection_vectors,
    descriptor_vectors,
    is_ordered,
    retrieval_pairs,
)
from rord.pipelines.rotation.orient import default_conf as ORIENT_CONF
from rord.pipelines.rotation.orient import orient_collection
from rord.pipelines.stores.distributed import extract_distributed, match_distributed
from rord.pipelines.stores.extract import extract_to_store, extractor_meta
from rord.pipelines.stores.glue import match_store
from rord.pipelines.stores.oriented import orientation_meta, read_turns
from rord.presets import (
    extraction_conf,
    load_model,
)

# the orient stage's pairwise estimates as they come: a killed orient stage resumes from them
ESTIMATES = "orient-estimates.jsonl"
# COLMAP's SIFT extracted by the pairs stage for retrieval, taken over by the sift stage
SIFT_EXTRACTED = "sift-extracted.db"


def say(progress: bool, text: str) -> None:
    if progress:
        print(f"reconstruct: {text}", file=sys.stderr, flush=True)


class Run:
    """One ``reconstruct`` call: the merged conf, the state file and what the stages report."""

    def __init__(self, images, out: Path, c: dict, progress: bool) -> None:
        self.c, self.out, self.progress = c, out, progress
        self.pipe = pipeline(c["matcher"])
        self.device = resolve_device(c["device"])
        self.dask = c["scheduler"] is not None or c["workers"] is not None
        if self.dask:
            check_scheduler(c["scheduler"], c["workers"])
        self.root, names = list_images(images)
        # a byte-identical copy adds a pair of zero baseline and a retrieval neighbour of no use:
        # mapped without it, then given its original's pose (mapping.pose_copies)
        self.copies = identical_files(self.root, names)
        self.names = [n for n in names if n not in self.copies]
        if len(self.names) < 2:
            raise RordError(f"fewer than two readable images in {images}: nothing to reconstruct")
        self.given = (
            read_turns(c["orientation"], self.names, c["turn"], c["keep_deg"])
            if c["orientation"]
            else None
        )
        out.mkdir(parents=True, exist_ok=True)
        order = SIFT_STAGES if self.pipe["sift"] else LEARNED_STAGES
        self.state = RunState(out, settings(c, self.names, self.root), order)
        self.timings: dict[str, float] = {}
        self.problems: list[str] = [
            f"{n}: the same file as {first}; not mapped, given its pose"
            for n, first in self.copies.items()
        ]
        self.failed: dict[str, str] = {}
        self.not_oriented: list[str] = []
        self.turns: dict[str, tuple[float, float]] = {}
        # the learned extraction: its images (a second round adds to them) and its extractor
        self.scope: list[str] = []
        self.extracted: set[str] = set()
        self.extractor = None

    def stage(self, name: str, outputs: tuple[Path, ...], fn) -> dict:
        """Run ``fn() -> info`` unless the stage is done with its outputs in place. A stage that
        runs removes every later stage's output first: those were made from its old output (its
        own partial output stays, for the stores to resume from)."""
        if not self.state.done(name, *outputs):
            order = self.state.order
            for later in order[order.index(name) + 1 :]:
                for f in OUTPUTS[later]:
                    p = self.out / f
                    if p.is_dir():
                        shutil.rmtree(p)
                    elif p.exists():
                        p.unlink()
            say(self.progress, f"{name} …")
            t0 = time.perf_counter()
            info = fn()
            self.state.finish(name, {"seconds": time.perf_counter() - t0, **info})
        info = self.state.info(name)
        self.timings[name] = info["seconds"]
        return info

    def sift_options(self) -> tuple:
        """(camera, single_camera, max_edge, max_keypoints, device) of COLMAP's SIFT."""
        c = self.c
        camera = colmap.parse_camera(c["camera"]) if c["camera"] else None
        return camera, c["single_camera"], c["max_edge"], c["max_keypoints"], self.device

    # -- the stages ------------------------------------------------------------------------------
    def plan(self, names: list[str]) -> list[tuple[str, str]]:
        pairs_file = self.out / "pairs.txt"

        def run() -> dict:
            mode, info = self.c["pairs"], {}
            if mode not in PAIR_MODES:
                pairs, info = self._listed_pairs(mode, names)
            else:
                if mode == "auto" and len(names) <= self.c["exhaustive_max"]:
                    mode = "exhaustive"
                if mode in ("auto", "retrieval"):
                    pairs, info = self._retrieval(names, mode)
                elif mode == "exhaustive":
                    pairs = exhaustive(names)
                else:
                    pairs = sequential(names, self.c["window"])
                info["mode"] = info.get("mode", mode)
            write_pairs(pairs_file, pairs)
            return {"pairs": len(pairs), **info, "graph": pair_graph(names, pairs)}

        info = self.stage("pairs", (pairs_file,), run)
        pairs = read_pairs(pairs_file)
        graph = info.get("graph") or pair_graph(names, pairs)
        lo, mid, hi = graph["degree"]
        say(self.progress, f"pairs: {info['pairs']}, {mid:g} per image (min {lo}, max {hi})")
        self.problems += graph_problems(graph)
        if info.get("skipped"):
            missing = info["missing"]
            self.problems.append(
                f"{self.c['pairs']}: {info['skipped']} pair(s) skipped: they name images not in "
                f"the collection ({', '.join(missing[:5])}{' …' if len(missing) > 5 else ''})"
            )
        return pairs

    def _listed_pairs(self, path: str, names: list[str]) -> tuple[list, dict]:
        """A pair list's pairs of two images of the collection, each once; the rest are counted
        and their unknown names kept for the summary (a list for a larger folder is fine)."""
        keep, seen, pairs, missing, skipped = set(names), set(), [], {}, 0
        for a, b in read_pairs(path):
            key = frozenset((a, b))
            if a == b or key in seen:
                continue
            seen.add(key)
            if a in keep and b in keep:
                pairs.append((a, b))
            else:
                skipped += 1
                missing |= {n: None for n in (a, b) if n not in keep}
        if not pairs:
            raise RordError(f"no pair of {path} names two images of the collection")
        return pairs, {"mode": "list", "skipped": skipped, "missing": list(missing)}

    def _retrieval(self, names: list[str], mode: str) -> tuple[list, dict]:
        """Retrieval pairs; 'auto': a collection in sequence order (most consecutive images are
        each other's retrieval neighbours) keeps its sequential pairs, retrieval's added as loop
        candidates."""
        k = int(self.c["num_matched"])
        info: dict = {"mode": "retrieval"}
        if self.pipe["sift"]:  # COLMAP's SIFT once: retrieval's, then the sift stage's to match
            extracted = self.out / SIFT_EXTRACTED
            say(self.progress, f"pairs: COLMAP's SIFT of {len(names)} images for retrieval")
            ext = colmap_sift.sift_extract(self.root, names, extracted, *self.sift_options())
            info["canvas_cameras"] = ext["canvas_cameras"]
            ok, vectors = descriptor_vectors(
                lambda: colmap_sift.database_descriptors(extracted),
                counts=colmap_sift.database_images(extracted),
            )
        else:
            ok, vectors, _ = collection_vectors(
                {n: self.root / n for n in names}, progress=self.progress
            )
        pairs = retrieval_pairs(ok, vectors, k)
        if mode == "auto":
            ordered, share = is_ordered(vectors)
            info |= {"ordered_share": round(share, 3)}
            if ordered:
                seq = sequential(names, self.c["window"])
                have = set(seq)
                pairs = seq + [p for p in pairs if p not in have and p[::-1] not in have]
                info["mode"] = "sequential+retrieval"
            else:
                info["mode"] = "retrieval"
            say(
                self.progress,
                f"pairs: {info['mode']} ({len(names)} images; in {100 * share:.0f} % of consecutive "
                "pairs one is among the other's two nearest by retrieval: "
                + ("a sequence" if ordered else "unordered")
                + ")",
            )
        return pairs, info

    def orient(
        self, pairs: list[tuple[str, str]], given: dict[tuple[str, str], float] | None = None
    ) -> None:
        """The ``orient`` stage (unless given a file or turned off): the turns of ``self.turns``;
        ``given``: pairs whose relative angle a model's cameras tell (not estimated)."""
        c = self.c
        if self.given is not None:
            self.turns = self.given
            return
        if not c["orient"]:
            return
        orient_file = self.out / "orientation.txt"

        def run() -> dict:
            oc = merge_conf(ORIENT_CONF, c["orient_conf"])
            oc["estimate"] = dict(oc["estimate"]) | {"device": self.device}
            o = orient_collection(
                {n: self.root / n for n in self.names if n not in self.failed},
                pairs, oc, self.progress, resume=self.out / ESTIMATES,
                scheduler=c["scheduler"], workers=c["workers"], given=given,
            )  # fmt: skip
            o.write(orient_file)
            return {"not_oriented": o.not_oriented, "problems": o.problems}

        info = self.stage("orient", (orient_file,), run)
        self.turns = read_turns(orient_file, self.names, c["turn"], c["keep_deg"])
        self.not_oriented = info["not_oriented"]
        self.problems += info["problems"]

    def extract(self, names: list[str], scope: list[str] | None = None) -> Path:
        """The ``extract`` stage: the learned features of ``names`` → features.h5. ``scope``:
        the images a later round may add (``extract_into``), whose turns the store records."""
        features = self.out / "features.h5"
        self.scope = list(scope or names)

        def run() -> dict:
            return self.extract_into(features, names)

        info = self.stage("extract", (features,), run)
        self.failed.update(info["failed"])
        self.extracted = set(names)
        return features

    def extract_into(self, features: Path, names: list[str]) -> dict:
        """The learned features of ``names`` into ``features`` (upright by ``self.turns``, the
        store's settings those of ``self.scope``, so a later call adds to it); the images
        already there are skipped (the store resumes) → {failed, turned, images}."""
        c, model = self.c, self.pipe["extractor"]
        wanted = set(self.scope)
        turns = {n: t for n, t in self.turns.items() if n in wanted}
        ori = orientation_meta(turns, c["turn"], c["keep_deg"]) if turns else None
        if self.dask:
            spec = {
                "model": model,
                "weights": None,
                "device": self.device,
                "max_keypoints": c["max_keypoints"],
                "multiscale": None,
                "max_edge": c["max_edge"],
            }
            res = extract_distributed(
                self.root, names, features, spec, False, c["scheduler"], c["workers"],
                turns=turns or None, orientation=ori,
            )  # fmt: skip
        else:
            if self.extractor is None:  # loaded once: a second round reuses it
                ex_conf = extraction_conf(model, self.device, c["max_keypoints"], c["max_edge"])
                self.extractor = load_model(model, None, ex_conf)
            ex = self.extractor
            meta = extractor_meta(ex, model, None, False)
            meta.pop("device", None)  # where it ran is not what it gives: resumable anywhere
            if turns:
                meta["orientation"] = ori
            res = extract_to_store(
                ex, self.root, names, features, meta, show_progress=self.progress,
                turns=turns or None,
            )  # fmt: skip
        return {
            "failed": res["failed"],
            "turned": sum(1 for t, _ in turns.values() if t),
            "images": len(names),
        }

    def match(
        self,
        features: Path,
        pairs: list[tuple[str, str]],
        ranked: dict[str, list[tuple[str, str]]] | None = None,
        links: list[tuple[str, str]] = (),
        seen: set[frozenset] | None = None,
    ) -> tuple[Path, list[tuple[str, str]]]:
        """The ``match`` stage → (matches.h5, the pairs matched). With ``ranked`` (each image SIFT
        left out → its partners, best first) in two rounds: each image's ``learned_first`` best
        and the ``links`` among them, then the rest of its partners only for an image with fewer
        than two pairs of at least ``learned_strong`` matches, so an image the first round ties
        in costs no more pairs (``seen``: the pairs SIFT found matches for; ``second_round``).
        The second round's images that the first did not need are extracted then."""
        c, matches = self.c, self.out / "matches.h5"
        first = c["learned_first"] if ranked is not None else None
        allowed = set(pairs)

        def match(todo: list[tuple[str, str]]) -> dict:
            glue = self.pipe["matcher"]
            glue_conf = {"device": self.device} if glue else None
            if self.dask:
                return match_distributed(
                    features, todo, matches, None, c["scheduler"], c["workers"],
                    matcher=glue, glue_conf=glue_conf,
                )  # fmt: skip
            return match_store(
                features, todo, matches, glue, None, glue_conf, show_progress=self.progress
            )

        def run() -> dict:
            if first is None:
                res = match(pairs)
                return {"failed": res["failed"], "pairs": len(pairs), "matched": pairs}
            one = ({p for lst in ranked.values() for p in lst[:first]} | set(links)) & allowed
            todo = [p for p in pairs if p in one]
            res = match(todo)
            counts = match_counts(matches, todo)
            more = second_round(ranked, first, counts, c["learned_strong"], seen) & allowed
            rounds, failed = [len(todo)], {}
            if more - one:
                # the second round's images the first did not need: extracted now
                new = {x for p in more - one for x in p} - self.extracted
                if new:
                    wanted = [n for n in self.scope if n in new]
                    failed = self.extract_into(features, wanted)["failed"]
                    self.extracted |= new
                    more = {p for p in more if p[0] not in failed and p[1] not in failed}
                todo = [p for p in pairs if p in one or p in more]
                rounds.append(len(todo) - rounds[0])
                say(self.progress, f"match: a second round of {rounds[1]} pairs")
                res = match(todo)
            return {
                "failed": res["failed"], "pairs": len(todo), "rounds": rounds, "matched": todo,
                "extract_failed": failed,
            }  # fmt: skip

        info = self.stage("match", (matches,), run)
        self.failed.update(info.get("extract_failed", {}))
        self.problems += list(info["failed"].values())
        return matches, [tuple(p) for p in info["matched"]]

    def map(
        self,
        stage: str,
        database: Path,
        sparse: Path,
        expected: int,
        fallback: bool = True,
        reference: list[dict] | None = None,
    ) -> list[dict]:
        """The ``stage`` of COLMAP's mapper into ``sparse`` (``mapping.map_attempts``: seeded
        attempts, the other mapper after a bad start unless ``fallback`` is off; ``reference``:
        SIFT's models, whose largest the attempts should agree with)."""
        c = self.c
        kind = mapper_for(c["mapper"], expected)

        def run() -> dict:
            if c["mapper"] == "auto":
                say(self.progress, f"{stage}: COLMAP's {kind} mapper ({expected} images)")
            rotations = colmap.model_rotations(reference[0]["path"]) if reference else None
            return map_attempts(
                database, self.root, sparse, expected, kind, c["mapper_options"],
                c["map_attempts"], refine=c["camera"] is None, fallback=fallback,
                reference=rotations,
            )  # fmt: skip

        info = self.stage(stage, (sparse,), run)
        if info.get("uncapped"):
            self.problems.append(
                f"{stage}: the global mapper's cameras came out faulty with "
                f"{colmap.GLOBAL_CONF['mapper']['track_required_tracks_per_view']} tracks an "
                "image; it mapped again with COLMAP's own options"
            )
        if info.get("mapper", kind) != kind:
            self.problems.append(
                f"{stage}: COLMAP's {kind} mapper started badly; the model of its "
                f"{info['mapper']} mapper was kept"
            )
        return info["models"]


def second_round(
    ranked: dict[str, list[tuple[str, str]]],
    first: int,
    counts: dict[frozenset, int],
    strong: int,
    seen: set[frozenset] | None = None,
) -> set[tuple[str, str]]:
    """The learned matcher's second round: the partners after the ``first`` of each image
    (``ranked``: image → its partners, best first) with fewer than two first-round pairs of at
    least ``strong`` matches (``counts``: {a, b} → matches of each pair matched so far). A pair
    with another left-out image counts only when that one is tied to an image SIFT registered
    by strong pairs (directly or through other such images): left-out views of one side of a
    scene match each other well and still tie nothing to the model (duck-queen as shot: three
    such images, 114–316 inliers among themselves, 15–17 to the rest).

    ``seen``: the pairs where SIFT found matches (None: not known). An image whose first round
    found no pair of even ``strong / 2`` matches to the model goes on only to the partners in
    ``seen``: SIFT ranked its partners, its best did not tie it in, and the ones SIFT saw
    nothing of did no better on duck-queen (13–29 learned matches each, 15–18 pairs a run).
    An image SIFT saw nothing of at all keeps every partner: its ranking said nothing."""
    pairs = [tuple(key) for key, n in counts.items() if n >= strong and len(key) == 2]
    names = sorted({x for p in pairs for x in p})
    anchored = {
        x for g in connected_groups(names, pairs) if any(o not in ranked for o in g) for x in g
    }  # the left-out images that strong pairs tie to a registered one
    held: dict[str, int] = {}
    best: dict[str, int] = {}  # each left-out image's most matches with the model, first round
    for key, n in counts.items():
        if len(key) != 2:
            continue
        p = tuple(key)
        for x, o in (p, p[::-1]):
            if o not in ranked or o in anchored:
                best[x] = max(best.get(x, 0), n)
                if n >= strong:
                    held[x] = held.get(x, 0) + 1
    more = set()
    for x, lst in ranked.items():
        if held.get(x, 0) >= 2:
            continue
        rest = lst[first:]
        if seen is not None and best.get(x, 0) < strong / 2:
            if any(frozenset(p) in seen for p in lst):
                rest = [p for p in rest if frozenset(p) in seen]
        more |= set(rest)
    return more
