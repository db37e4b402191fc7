"""Publishing: the report files written, the finished folder put in place of the old one under a
lock, atomically, whatever kills the run; what killed runs left is tidied by the next."""

from __future__ import annotations

import ctypes
import errno
import fcntl
import json
import os
import shutil
import signal
import time
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from pathlib import Path

from ..bench import sha256
from ..errors import CmsnetError
from ..latency import peak_rss_mb
from ..report.html import write_html
from ..report.markdown import write_markdown
from .build import Built
from .facts import environment


@contextmanager
def output_lock(final: Path) -> Iterator[None]:
    """One writer per output folder: a second run fails clearly instead of corrupting the first.

    The lock file is removed on the way out (a failed run leaves the output folder as it found
    it, a created one included); a run that opened the file just before another removed it
    locks an unlinked file, so it checks it holds the file that is still there, and retries.
    """
    created = not final.parent.exists()
    final.parent.mkdir(parents=True, exist_ok=True)
    lock_path = final.parent / f".{final.name}.lock"
    while True:
        lock = open(lock_path, "a+")  # noqa: SIM115 (closed below, after the unlink)
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            lock.seek(0)
            holder = lock.read().strip() or "another process"
            lock.close()
            raise CmsnetError(
                f"another run ({holder}) is writing this output; try again later", final
            ) from None
        try:
            if os.stat(lock_path).st_ino == os.fstat(lock.fileno()).st_ino:
                break
        except FileNotFoundError:
            pass
        lock.close()
    try:
        lock.seek(0)
        lock.truncate()
        lock.write(f"pid {os.getpid()}")
        lock.flush()
        yield
    finally:
        lock_path.unlink(missing_ok=True)  # still locked: no other run holds this inode
        lock.close()
        if created:
            with suppress(OSError):  # not empty: the artefact was published
                final.parent.rmdir()


@contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """Turn SIGTERM into KeyboardInterrupt so the temporary folder is cleaned up on the way out."""

    def handler(signum: int, frame: object) -> None:
        raise KeyboardInterrupt(f"signal {signum}")

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def clean_stale(final: Path) -> None:
    """Tidy what runs that were killed left (SIGKILL leaves no chance to clean): their temporary
    folders are removed, and an artefact one moved aside is put back if nothing replaced it."""
    for stale in final.parent.glob(f".{final.name}.tmp-*"):
        pid = stale.name.rsplit("-", 1)[-1]
        if pid.isdigit() and not Path(f"/proc/{pid}").exists():
            shutil.rmtree(stale, ignore_errors=True)
    for old in final.parent.glob(f".{final.name}.old-*"):
        pid = old.name.rsplit("-", 1)[-1]
        if pid.isdigit() and not Path(f"/proc/{pid}").exists():
            if final.exists():
                shutil.rmtree(old, ignore_errors=True)
            else:
                os.replace(old, final)


_AT_FDCWD = -100
_RENAME_EXCHANGE = 2  # linux/fs.h


def _exchange(a: Path, b: Path) -> bool:
    """Swap two directories in one step (Linux ``renameat2(RENAME_EXCHANGE)``, through libc:
    Python's ``os`` has no binding). False where the C library, kernel or filesystem lacks it."""
    renameat2 = getattr(ctypes.CDLL(None, use_errno=True), "renameat2", None)
    if renameat2 is None:
        return False
    if renameat2(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.ENOTSUP):
        return False
    raise OSError(err, os.strerror(err), str(a), None, str(b))


#: Test hook (tests/test_reliability.py): when set, a run that replaces an artefact writes this
#: file and sleeps inside the publishing window, so a test can kill it exactly there. Unset, as in
#: every normal run, it does nothing.
PAUSE_IN_PUBLISH = "CMSNET_TEST_PAUSE_IN_PUBLISH"


def _pause_for_tests() -> None:
    marker = os.environ.get(PAUSE_IN_PUBLISH)
    if marker:
        Path(marker).write_text(str(os.getpid()))
        time.sleep(60)


def put_in_place(tmp: Path, final: Path) -> None:
    """Put the finished ``tmp`` at ``final``; the state a rerun would have resumed from goes."""
    _swap_into_place(tmp, final)
    shutil.rmtree(resume_folder(final), ignore_errors=True)


def _swap_into_place(tmp: Path, final: Path) -> None:
    """Put ``tmp`` at ``final`` so that ``final`` is, at every instant, either the previous
    artefact or the new one, whatever kills the run.

    An existing artefact is swapped with ``tmp`` in one atomic exchange (``tmp`` then holds the
    old one, removed here or, after a SIGKILL, by the next run). It keeps ``final`` a plain
    folder, unlike a versioned folder behind a symlink, which archivers, ``scp -r`` and target
    deploy scripts treat differently. Where the filesystem cannot exchange (NFS, old kernels),
    the old artefact is renamed aside first and put back on an interrupt, or by the next run
    after a SIGKILL (:func:`clean_stale`).
    """
    if not final.exists():
        os.replace(tmp, final)
        return
    if _exchange(tmp, final):
        _pause_for_tests()
        shutil.rmtree(tmp, ignore_errors=True)
        return
    old = final.parent / f".{final.name}.old-{os.getpid()}"
    os.replace(final, old)
    try:
        _pause_for_tests()
        os.replace(tmp, final)
    except BaseException:
        os.replace(old, final)
        raise
    shutil.rmtree(old, ignore_errors=True)


def resume_folder(final: Path) -> Path:
    """Beside the artefact folder ``final``: the state an interrupted run of it resumes from."""
    return final.parent / f".{final.name}.resume"


def publish(tmp: Path, final: Path) -> None:
    """Put a folder finished elsewhere (a sweep's staging folder) at ``final``, as a run does."""
    with output_lock(final):
        clean_stale(final)
        put_in_place(tmp, final)


def write_report(built: Built, seconds: float) -> None:
    """report.json (with the kept files' hashes), report.md and report.html into the folder."""
    report, workdir = built.report, built.workdir
    report["files"] = {
        p.name: {"bytes": p.stat().st_size, "sha256": sha256(p)} for p in sorted(workdir.iterdir())
    }
    report["artifact_sha256"] = report["files"][built.artifact.name]["sha256"]
    report["artifact_bytes"] = report["files"][built.artifact.name]["bytes"]
    report["environment"] = environment(built.recipe.report.latency.threads)
    report["seconds"] = round(seconds, 1)
    report["memory"]["peak_rss_mb"] = round(max(built.peak_rss_mb, peak_rss_mb()), 1)
    (workdir / "report.json").write_text(json.dumps(report, indent=2))
    write_markdown(report, workdir / "report.md")
    write_html(
        report, workdir / "report.html", examples=(built.images, built.labels, built.predictions)
    )
