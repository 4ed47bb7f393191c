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
    return start_checks(s, known, keep)()


def start_checks(s: Session, known: Known, keep: bool = False) -> Callable[[], Known]:
    """:func:`checked_ahead` started: the checks run in their threads from now on, and the
    function returned waits for them and gives the lookup. Meanwhile the caller's thread may do
    its own work (the engine imports the modules of the run's first stage: issue 22, start-up):
    decoding and OpenCV's checks release the GIL, imports hold it, so the two overlap on two
    cores. The function returned must be called (it ends the threads), once."""
    root = s.root
    todo = [r for r in dict.fromkeys(session_image_paths(s)) if known(r) is None]
    n = worker_count(len(todo))
    if n < 2:
        return lambda: known
    from pipeline.common.images import check_image

    size = (s.manifest.cameras.left.width, s.manifest.cameras.left.height)

    def check(rel: str) -> list[str] | None:
        try:
            return check_image(root, rel, size, keep=keep)
        except SessionError:
            return None

    ex = ThreadPoolExecutor(n)
    futures = [ex.submit(check, rel) for rel in todo]

    def finish() -> Known:
        try:
            ahead = dict(zip(todo, (f.result() for f in futures)))
        finally:
            ex.shutdown(cancel_futures=True)

        def lookup(rel: str) -> list[str] | None:
            found = known(rel)
            return found if found is not None else ahead.get(rel)

        return lookup

    return finish
