"""Thread counts a process fixes at its start, so that a run's numbers do not depend on
the host's core count or on OMP_NUM_THREADS.

numpy's BLAS (OpenBLAS) splits some reductions over its threads, and the split changes
the last bits of a result: the learner's LQR steps and dynamics fits on 1 and 2 BLAS
threads gave a Pusher run's iteration 1 costs of 67.01471660646 and 67.01471660124
(docs/benchmarks.md, "The learner's BLAS threads"). Left alone, OpenBLAS takes one
thread per core, or OMP_NUM_THREADS, so the same command on another host would compute
otherwise.
"""

from __future__ import annotations

from threadpoolctl import threadpool_limits


def pin_blas_threads(n: int) -> None:
    """Run every BLAS library loaded in this process (numpy's OpenBLAS) on `n` threads
    from now on; torch's intra-op threads are set apart (`torch.set_num_threads`)."""
    if n < 1:
        raise ValueError(f"BLAS threads must be at least 1, got {n}")
    threadpool_limits(limits=n, user_api="blas")
