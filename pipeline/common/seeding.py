"""Seeding the libraries' own random generators from a stage's seed."""

from __future__ import annotations

import cv2


def seed_opencv(seed: int) -> None:
    """Seed OpenCV's global generator (its RANSAC and k-means draw from it).

    Parameters
    ----------
    seed : int
        The stage's seed (``StageContext.seed``); reduced to OpenCV's 31-bit range.
    """
    cv2.setRNGSeed(int(seed) % (2 ** 31))
