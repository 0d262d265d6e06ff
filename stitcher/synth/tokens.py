"""Deterministic nuScenes-style tokens (32 hex digits) derived from the seed and a record's identity."""

from __future__ import annotations

import hashlib


class Tokens:
    """Token factory: the same (seed, namespace, parts) always gives the same token."""

    def __init__(self, seed: int, namespace: str):
        self.prefix = f"{seed}|{namespace}|"

    def __call__(self, *parts: object) -> str:
        return hashlib.md5((self.prefix + "|".join(map(str, parts))).encode()).hexdigest()
