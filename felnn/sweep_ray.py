"""The Ray backend of :func:`felnn.run_sweep`: each batch is a Ray task.

Ray is an optional extra (``pip install felnn[ray]``). A task whose worker or node
dies is retried by Ray up to ``retries`` times (``max_retries``); an exception raised
by the batch itself is not retried (it would fail the same way) and reaches the
driver. Results come back to the driver, which writes each point to the sweep's
cache in ``<out>/points`` as its batch finishes, so an interrupted sweep resumes from
the same output folder whichever backend ran it.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator

__all__ = ["RaySession", "ray_map"]


def _ray():
    try:
        import ray
    except ImportError:
        raise ImportError("the Ray backend needs Ray: pip install 'felnn[ray]'") from None
    return ray


class RaySession:
    """Ray joined for a sweep: a running instance, the cluster at ``address``
    (``"auto"``, ``"ray://host:10001"``), or a local one started here (then shut down
    by :meth:`close`).

    Attributes:
        cpus: The cluster's CPUs (how many batches can run at once).
    """

    def __init__(self, address: str | None = None, num_cpus: int | None = None) -> None:
        ray = _ray()
        self.started = not ray.is_initialized()
        if self.started:
            ray.init(address=address, num_cpus=num_cpus if address is None else None, include_dashboard=False,
                     log_to_driver=False, configure_logging=False)  # fmt: skip
        self.cpus = max(1, int(ray.cluster_resources().get("CPU", 1)))

    def map(self, fn: Callable[[dict], list], specs: list[dict], retries: int = 3) -> Iterator[list]:
        """``fn(spec)`` for every spec as Ray tasks; yields results as tasks finish.

        Args:
            fn: A module-level function (Ray ships it by reference).
            specs: Plain-data arguments, one task each.
            retries: Retries of a task whose worker died.
        """
        if isinstance(retries, bool) or not isinstance(retries, int) or retries < 0:
            raise ValueError(f"retries must be a non-negative integer, got {retries!r}")
        ray = _ray()
        task = ray.remote(num_cpus=1, max_retries=retries, retry_exceptions=False)(fn)
        pending = [task.remote(spec) for spec in specs]
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            yield ray.get(done[0])

    def close(self) -> None:
        """Shut Ray down if this session started it."""
        if self.started:
            _ray().shutdown()
            self.started = False


def ray_map(fn: Callable[[dict], list], specs: list[dict], *, address: str | None = None, retries: int = 3,
            num_cpus: int | None = None) -> Iterator[list]:  # fmt: skip
    """``fn(spec)`` for every spec as Ray tasks, in a :class:`RaySession` of its own."""
    session = RaySession(address, num_cpus)
    try:
        yield from session.map(fn, specs, retries)
    finally:
        session.close()
