"""The session's images checked side by side before a run (``load_session`` checks them one
after another: at 2048² the 26 images of a session take 2.6 s CPU to decode and check)."""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from pipeline.common.errors import SessionError
from pipeline.common.workers import worker_count
from pipeline.session.manifest import load_session

Known = Callable[[str], "list[str] | None"]


def checked_ahead(root: Path, known: Known) -> Known:
    """``known`` (the findings of images an earlier run checked, by session-relative path)
    plus those of the images no earlier run checked, checked now in
    :func:`~pipeline.common.workers.worker_count` threads (decoding releases the GIL).

    An image whose check raises is left out: ``load_session`` checks it again, in its order
    of the images, so the refusal named is the one a single thread names; so is a problem of
    the manifest (then nothing is checked ahead).

    Parameters
    ----------
    root : Path
        The session folder.
    known : callable
        ``known(rel)`` → the findings (warnings) of an earlier check, or None.
    """
    try:
        s = load_session(root, check_images=False)
    except SessionError:
        return known
    rels = [r for sides in (*s.calibration_images().values(), *s.registration_images().values())
            for r in sides.values()]
    rels += list(s.survey_images().values()) + list(s.lazma_images().values())
    todo = [r for r in dict.fromkeys(rels) if known(r) is None]
    n = worker_count(len(todo))
    if n < 2:
        return known
    from pipeline.common.images import check_image

    size = (s.manifest.cameras.left.width, s.manifest.cameras.left.height)

    def check(rel: str) -> list[str] | None:
        try:
            return check_image(root, rel, size)
        except SessionError:
            return None

    with ThreadPoolExecutor(n) as ex:
        ahead = dict(zip(todo, ex.map(check, todo)))

    def lookup(rel: str) -> list[str] | None:
        found = known(rel)
        return found if found is not None else ahead.get(rel)

    return lookup
