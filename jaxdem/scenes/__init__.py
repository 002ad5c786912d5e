"""Scenes: binary collisions (`collision`), chute flow down an inclined plane
(`chute`), packings poured into a box or a silo and settled (`container`), and the
builders they share: lattice fills, settling, random packings (`packing`)."""
