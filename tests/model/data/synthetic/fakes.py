"""Shared by the synthetic-scene tests: the render modes and a FlyingThings-style scene setting."""

from __future__ import annotations

RENDERS = ("point", "area")
PHOTO_SCENES = dict(photo_prob=0.8, curved_prob=0.6, min_objects=3, max_objects=8)
