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

__all__ = ["ray_map"]


def ray_map(fn: Callable[[dict], list], specs: list[dict], *, address: str | None = None, retries: int = 3,
            num_cpus: int | None = None) -> Iterator[list]:  # fmt: skip
    """``fn(spec)`` for every spec as Ray tasks; yields results as tasks finish.

    Args:
        fn: A module-level function (Ray ships it by reference).
        specs: Plain-data arguments, one task each.
        address: The cluster to join (``"auto"``, ``"ray://host:10001"``); None joins
            a running local instance or starts one.
        retries: Retries of a task whose worker died.
        num_cpus: CPUs of a local instance this call starts (None: all).
    """
    try:
        import ray
    except ImportError:
        raise ImportError("the Ray backend needs Ray: pip install 'felnn[ray]'") from None
    if isinstance(retries, bool) or not isinstance(retries, int) or retries < 0:
        raise ValueError(f"retries must be a non-negative integer, got {retries!r}")
    started = False
    if not ray.is_initialized():
        ray.init(address=address, num_cpus=num_cpus if address is None else None, include_dashboard=False,
                 log_to_driver=False, configure_logging=False)  # fmt: skip
        started = True
    try:
        task = ray.remote(num_cpus=1, max_retries=retries, retry_exceptions=False)(fn)
        pending = [task.remote(spec) for spec in specs]
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            yield ray.get(done[0])
    finally:
        if started:
            ray.shutdown()
