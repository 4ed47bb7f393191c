"""The session's images checked side by side before a run (``load_session`` checks them one
after another: at 2048² the 26 images of a session take 2.6 s CPU to decode and check), their
pixels kept for the run's stages (:func:`pipeline.common.images.keep_decoded`)."""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

from pipeline.common.errors import SessionError
from pipeline.common.workers import worker_count
from pipeline.session.manifest import Session, session_image_paths

Known = Callable[[str], "list[str] | None"]


def checked_ahead(s: Session, known: Known, keep: bool = False) -> Known:
    """``known`` (the findings of images an earlier run checked, by session-relative path)
    plus those of the images no earlier run checked, checked now in
    :func:`~pipeline.common.workers.worker_count` threads (decoding releases the GIL).

    An image whose check raises is left out: ``load_session`` checks it again, in its order
    of the images, so the refusal named is the one a single thread names.

    Parameters
    ----------
    s : Session
        The session, opened (:func:`pipeline.session.manifest.open_session`).
    known : callable
        ``known(rel)`` → the findings (warnings) of an earlier check, or None.
    keep : bool
        Keep each checked image's pixels in this process, for the stages that read it
        (:func:`pipeline.common.images.keep_decoded`; the caller forgets them after the run).
    """
    root = s.root
    todo = [r for r in dict.fromkeys(session_image_paths(s)) if known(r) is None]
    n = worker_count(len(todo))
    if n < 2:
        return known
    from pipeline.common.images import check_image

    size = (s.manifest.cameras.left.width, s.manifest.cameras.left.height)

    def check(rel: str) -> list[str] | None:
        try:
            return check_image(root, rel, size, keep=keep)
        except SessionError:
            return None

    with ThreadPoolExecutor(n) as ex:
        ahead = dict(zip(todo, ex.map(check, todo)))

    def lookup(rel: str) -> list[str] | None:
        found = known(rel)
        return found if found is not None else ahead.get(rel)

    return lookup
