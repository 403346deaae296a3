"""The rotation between images: the pair estimate, the front-end that puts any upright matcher
behind it, and (``orient``) the orientation of a whole collection."""
