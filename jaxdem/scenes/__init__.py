"""Scenes: binary collisions (`collision`), chute flow down an inclined plane
(`chute`), packings and settling (`packing`)."""
