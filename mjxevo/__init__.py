"""mjxevo: evolving modular robots with lifetime learning on batched MuJoCo MJX / MuJoCo C."""

import os as _os
from importlib import metadata as _metadata


def _avoid_cpu_pool_wedge() -> None:
    """Run XLA's CPU Eigen work single-threaded (before JAX starts its CPU client).

    With jaxlib 0.10 the multithreaded Eigen pool of XLA's CPU runtime sometimes wedges
    while a vmapped result is materialised: every worker idles in its queue and the
    result never becomes ready (seen here with MJX-on-CPU rollouts; the same stacks and
    this workaround are reported upstream).  Single-threaded Eigen costs ~15 % on CPU
    JAX work and touches nothing on a GPU.  Applied only to jaxlib 0.10, where it was
    tested: XLA aborts on flags it does not know, so it is not pushed onto other versions.
    """
    flags = _os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_multi_thread_eigen" in flags or _os.environ.get("MJXEVO_KEEP_XLA_FLAGS"):
        return
    try:
        version = _metadata.version("jaxlib")
    except _metadata.PackageNotFoundError:
        return
    if version.startswith("0.10."):
        _os.environ["XLA_FLAGS"] = (flags + " --xla_cpu_multi_thread_eigen=false").strip()


_avoid_cpu_pool_wedge()
