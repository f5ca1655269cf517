import json
import os
import subprocess
import sys

import pytest

from pigps.threads import pin_blas_threads

# A fresh interpreter: the limit is process-wide and would outlive a test in this one.
CHILD = """
import hashlib, json, sys
import numpy as np
from threadpoolctl import threadpool_info
from pigps.threads import pin_blas_threads
pin_blas_threads(int(sys.argv[1]))
blas = [i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"]
rng = np.random.default_rng(0)
A, x = rng.standard_normal((3000, 3000)), rng.standard_normal(3000)
y = hashlib.sha256((A @ x).tobytes()).hexdigest()
print(json.dumps({"blas": blas, "y": y, "s": float(A.sum(0) @ x)}))
"""


def child(n: int, omp: str | None) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.endswith("_NUM_THREADS")}
    if omp is not None:
        env["OMP_NUM_THREADS"] = omp
    out = subprocess.run(
        [sys.executable, "-c", CHILD, str(n)], env=env, capture_output=True, text=True, check=True
    )
    return json.loads(out.stdout)


def test_pinned_blas_threads_hold_whatever_the_environment_says():
    one_env, two_env, unset = child(1, "1"), child(1, "2"), child(1, None)
    assert one_env["blas"] and set(one_env["blas"]) == {1}
    assert set(two_env["blas"]) == {1} and set(unset["blas"]) == {1}
    assert one_env["y"] == two_env["y"] == unset["y"] and one_env["s"] == two_env["s"]
    assert set(child(2, "1")["blas"]) == {2}


def test_a_thread_count_below_one_is_refused():
    with pytest.raises(ValueError, match="at least 1"):
        pin_blas_threads(0)
