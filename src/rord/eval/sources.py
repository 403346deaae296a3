"""Where an evaluated method's features come from, and their on-disk cache.

Every benchmark takes its features from a :class:`FeatureSource`: a registry model
(``rord.presets.load_model``), a folder of precomputed D2-Net ``.npz`` files, or an external command
that writes one. Features are cached on disk per method (keyed by the method's fingerprint and the
image's content), so re-running a benchmark or adding a method never re-extracts an image.
"""

from __future__ import annotations

import hashlib
import json
import re
import shlex
import subprocess
import tempfile
import time
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path

import numpy as np

from rord.conf import file_digest
from rord.errors import RordError
from rord.io.features import load_heads, save_npz
from rord.io.images import read_image, write_image
from rord.presets import bundled_file, extraction_conf, get_preset, load_model, matcher_conf
from rord.types import Features


def _safe_name(key: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", key).strip("_")[:120] or "image"


class FeatureSource:
    """One method under evaluation: where its features come from, and its on-disk cache.

    Exactly one of: a registry ``name`` (extracted with ``load_model``), ``features_dir`` (D2-Net
    .npz files: next to the image as ``<image>.<label>`` — D2-Net's own convention, which keeps
    datasets that share image names apart — or in the folder as ``<key>.npz``, ``<key>.<label>``,
    ``<key stem>.npz``),
    or ``features_cmd`` (a shell command with ``{image}`` and ``{output}`` placeholders that writes
    a D2-Net .npz). ``top_k`` keeps the best-scored keypoints per head at evaluation time.
    """

    def __init__(
        self,
        name: str | None = None,
        *,
        weights: list[str] | None = None,
        conf: dict | None = None,
        features_dir: str | Path | None = None,
        features_cmd: str | None = None,
        cache_dir: str | Path | None = None,
        label: str | None = None,
        top_k: int | None = None,
        extractor=None,
    ) -> None:
        given = sum(x is not None for x in (features_dir, features_cmd)) + (
            name is not None or extractor is not None
        )
        if given != 1:
            raise RordError("a method is a model name, a --features folder or a --features-cmd")
        self.top_k = top_k
        self.memory_items = 64
        self.extractor = extractor
        self.features_dir = Path(features_dir) if features_dir is not None else None
        self.features_cmd = features_cmd
        self.extract_seconds = 0.0
        self.num_extracted = 0
        self._memory: OrderedDict[str, dict[str, Features]] = OrderedDict()  # small LRU
        self._digests: dict[tuple, str] = {}
        if self.features_dir is not None:
            if not self.features_dir.is_dir():
                raise RordError(f"features folder not found: {self.features_dir}")
            self.label = label or self.features_dir.name
            self.info = {"source": "features", "path": str(self.features_dir.resolve())}
        elif features_cmd is not None:
            if "{image}" not in features_cmd or "{output}" not in features_cmd:
                raise RordError("--features-cmd needs the placeholders {image} and {output}")
            self.label = label or "cmd"
            self.info = {"source": "command", "command": features_cmd}
        else:
            if extractor is None:
                self.extractor = load_model(name, weights, conf)
            self.label = label or name or type(self.extractor).__name__
            self.info = {
                "source": "model",
                "name": name,
                **_describe(self.extractor, name, weights),
            }
            self.info["conf"] = conf or {}
        fp = hashlib.sha256(json.dumps(self.info, sort_keys=True, default=str).encode())
        self.fingerprint = fp.hexdigest()[:10]
        self.cache_dir = (
            Path(cache_dir) / f"{_safe_name(self.label)}-{self.fingerprint}" if cache_dir else None
        )

    def ensemble(self, conf: dict | None = None) -> dict:
        """The ensemble options for this method: the preset's own (``rord.presets``: the
        default's union rule), ``conf``'s over them; features from elsewhere: ``conf``'s."""
        return matcher_conf(self.info.get("name"), conf)

    @property
    def backend(self) -> str:
        """What really produced the features (shows a SIFT fallback of an untrained model)."""
        return str(self.info.get("backend", self.info["source"]))

    def features(
        self,
        path: str | Path,
        key: str,
        image: Callable[[], np.ndarray] | np.ndarray | None = None,
        tag: str = "",
    ) -> dict[str, Features]:
        """Features of the image at ``path`` (or of ``image()``, an image derived from it).

        ``key`` names the image for precomputed-feature lookups (e.g. 'v_graffiti/1.ppm');
        ``tag`` marks a derived image (rotated, IPM-warped) so it gets its own cache entry.
        """
        path = Path(path)
        if not path.is_file():
            raise RordError(f"image not found: {path}")
        st = path.stat()
        dkey = (str(path.resolve()), st.st_size, st.st_mtime_ns, tag)
        if self.features_dir is not None:  # precomputed: found by name, not by content
            digest = "|".join(map(str, dkey)) + "|" + key
        else:
            digest = self._digests.get(dkey)
            if digest is None:
                digest = self._digests[dkey] = file_digest(path, tag)
        if digest in self._memory:
            self._memory.move_to_end(digest)
            return self._limit(self._memory[digest])
        feats = None
        cache_file = None
        if self.cache_dir is not None and self.features_dir is None:
            cache_file = self.cache_dir / f"{_safe_name(key)}.{digest[:16]}.npz"
            if cache_file.is_file():
                feats = load_heads(cache_file, self.label)
        if feats is None:
            feats = self._compute(path, key, image, tag)
            if cache_file is not None:
                save_npz(cache_file, feats)
        self._memory[digest] = feats
        while len(self._memory) > self.memory_items:
            self._memory.popitem(last=False)
        return self._limit(feats)

    def _limit(self, feats: dict[str, Features]) -> dict[str, Features]:
        return {h: f.top_k(self.top_k) for h, f in feats.items()}

    def _load_image(self, path: Path, image) -> np.ndarray:
        if image is None:
            return read_image(path)
        return image() if callable(image) else image

    def _compute(self, path: Path, key: str, image, tag: str) -> dict[str, Features]:
        t0 = time.perf_counter()
        if self.features_dir is not None:
            out = self._lookup(path, key + (f".{tag}" if tag else ""), tag)
        elif self.features_cmd is not None:
            out = self._run_cmd(path, key, image, tag)
        else:
            out = self.extractor.extract(self._load_image(path, image))
        self.extract_seconds += time.perf_counter() - t0
        self.num_extracted += 1
        return out

    def _lookup(self, path: Path, key: str, tag: str) -> dict[str, Features]:
        base = self.features_dir / key
        cands = [
            Path(f"{path}.{tag + '.' if tag else ''}{self.label}"),  # D2-Net: next to the image
            Path(f"{base}.npz"),
            Path(f"{base}.{self.label}"),
            base.with_suffix(".npz") if base.suffix else Path(f"{base}.npz"),
        ]
        for c in cands:
            if c.is_file():
                return load_heads(c, self.label)
        raise RordError(
            f"no precomputed features for '{key}' in {self.features_dir} (tried {cands[1].name})"
        )

    def _run_cmd(self, path: Path, key: str, image, tag: str) -> dict[str, Features]:
        with tempfile.TemporaryDirectory(prefix="rord-feat-") as tmp:
            src = path
            if image is not None or tag:
                src = Path(tmp) / f"{_safe_name(key)}.png"
                write_image(src, self._load_image(path, image))
            out = Path(tmp) / "features.npz"
            cmd = self.features_cmd.format(
                image=shlex.quote(str(src)), output=shlex.quote(str(out))
            )
            r = subprocess.run(cmd, shell=True, capture_output=True, text=True)
            if r.returncode != 0:
                msg = (r.stderr or r.stdout).strip().splitlines()[-1:] or ["no output"]
                raise RordError(f"--features-cmd failed on {path} (exit {r.returncode}): {msg[0]}")
            if not out.is_file():
                raise RordError(f"--features-cmd wrote nothing to {{output}} for {path}")
            return load_heads(out, self.label)


def _describe(extractor, name: str | None, weights: list[str] | None) -> dict:
    """Backend and weights fingerprint: a cache made with SIFT fallback is not reused later."""
    kind = getattr(extractor, "kind", None)
    info: dict = {"backend": kind or type(extractor).__name__}
    info["heads"] = list(getattr(extractor, "heads", []) or [])
    conf = getattr(extractor, "conf", None)
    if isinstance(conf, dict):
        info["extractor_conf"] = {k: conf[k] for k in sorted(conf)}
    files = [Path(w) for w in (weights or [])]
    if not files and kind is None and name is not None:
        file = bundled_file(name)
        if file is not None and file.is_file():
            files = [file]
    info["weights"] = [
        {"path": str(f), "sha256": file_digest(f)[:16]} for f in files if f.is_file()
    ]
    parts = getattr(extractor, "parts", [getattr(extractor, "base", extractor)])
    nets = [getattr(p, "net", None) for p in parts]
    if any(n is not None for n in nets):  # the parameters themselves, whatever file they came from
        h = hashlib.sha256()
        for n in nets:
            for k, v in n.state_dict().items():
                h.update(k.encode())
                h.update(v.detach().float().cpu().numpy().tobytes())
        info["parameters_sha256"] = h.hexdigest()[:16]
    return info


def make_sources(
    methods: list[str],
    weights: list[str] | None = None,
    features: list[str] | None = None,
    features_cmd: list[str] | None = None,
    cache: str | None = None,
    top_k: int | None = None,
    device: str | None = None,
    max_keypoints: int | None = None,
    max_edge: int | None = None,
    multiscale: bool | None = None,
) -> list[FeatureSource]:
    """FeatureSources for the eval commands: registry ``methods`` (with ``weights`` given as
    METHOD=PATH, and the shared extraction options), ``features`` folders ([LABEL=]DIR) and
    ``features_cmd`` commands ([LABEL=]CMD)."""
    by_method: dict[str, list[str]] = {}
    for spec in weights or []:
        if "=" not in spec:
            raise RordError(f"--weights takes METHOD=PATH, got '{spec}'")
        m, p = spec.split("=", 1)
        by_method.setdefault(m, []).append(p)
    methods = [m for spec in (methods or []) for m in spec.split(",") if m]
    for m in by_method:
        if m not in methods:
            raise RordError(f"--weights given for '{m}', which is not in --methods")
    sources = []
    for m in methods:
        get_preset(m)  # an unknown name fails before anything is built
        conf = extraction_conf(m, device, max_keypoints, max_edge, multiscale)
        sources.append(
            FeatureSource(m, weights=by_method.get(m), conf=conf, cache_dir=cache, top_k=top_k)
        )
    for spec in features or []:
        label, _, path = spec.rpartition("=")
        sources.append(
            FeatureSource(features_dir=path, label=label or None, cache_dir=cache, top_k=top_k)
        )
    for spec in features_cmd or []:
        label, sep, cmd = spec.partition("=")
        if not sep or " " in label or "{" in label:
            label, cmd = f"cmd{len(sources)}", spec
        sources.append(FeatureSource(features_cmd=cmd, label=label, cache_dir=cache, top_k=top_k))
    if not sources:
        raise RordError("no methods to evaluate: give --methods, --features or --features-cmd")
    labels = [s.label for s in sources]
    if len(set(labels)) != len(labels):
        raise RordError(f"two methods share a label: {labels}")
    return sources
