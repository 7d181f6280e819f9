"""The executor of a command's work units: a Dask scheduler (``--scheduler
ADDRESS``), a local process pool (``--jobs``) or none (in this process)."""

from __future__ import annotations

import contextlib

from ._errors import CommandError

__all__ = ["executor_for"]

_MISSING_DASK = "--scheduler needs dask.distributed: pip install 'gtsam_rotfit[dask]'"


@contextlib.contextmanager
def executor_for(scheduler: str | None, jobs: int = 1, pool: bool = False):
    """The executor for ``--scheduler`` (a ``dask.distributed.Client``'s, the
    client closed on exit), else with ``pool`` and ``jobs > 1`` a local
    spawn process pool, else None (the caller's own default)."""
    if scheduler:
        try:
            from dask.distributed import Client
        except ImportError:
            raise CommandError(_MISSING_DASK, status=1) from None
        try:
            client = Client(scheduler, timeout="10s")
        except (OSError, TimeoutError, ValueError) as exc:
            raise CommandError(f"cannot reach the Dask scheduler {scheduler}: {exc}", status=1) from None
        try:
            yield client.get_executor()
        finally:
            client.close()
        return
    if pool and jobs > 1:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn")) as ex:
            yield ex
        return
    yield None
