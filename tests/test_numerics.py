"""crowdface.numerics: one BLAS thread for crowdface's numerics, and members that do not
depend on the process's BLAS threads."""

import os
import subprocess
import sys

import numpy as np
import pytest
from threadpoolctl import threadpool_info, threadpool_limits

from crowdface.numerics import numeric_build, one_blas_thread


def blas_threads() -> set[int]:
    return {lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"}


def test_an_entry_puts_the_process_on_one_blas_thread_and_leaves_it_there():
    """A caller on two BLAS threads: inside crowdface's numerics one, and one afterwards (a
    restore from one thread left another's batch on two; see one_blas_thread)."""
    @one_blas_thread
    def inside():
        return blas_threads()

    with threadpool_limits(limits=2):
        if blas_threads() != {2}:
            pytest.skip("OpenBLAS caps its threads at this machine's cores: one")
        assert inside() == {1}
        assert blas_threads() == {1}


def test_the_command_line_puts_every_command_on_one_blas_thread():
    """numpy's and scipy's own OpenBLAS both (a limit reaches only what is loaded: scipy's is
    imported after the command, and would show the count it started with)."""
    script = ("from typer.testing import CliRunner; from crowdface.cli import app; "
              "CliRunner().invoke(app, ['measurements', '--json']); "
              "import scipy.linalg; from threadpoolctl import threadpool_info; "
              "print(sorted({lib['num_threads'] for lib in threadpool_info() if lib['user_api'] == 'blas'}))")
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "2"}
    done = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, check=True)
    assert done.stdout.strip().splitlines()[-1] == "[1]"


def test_importing_crowdface_puts_its_process_on_one_blas_thread():
    """Before any entry: what a process builds once (the engine, the body's Jacobians) is built
    on one thread whatever is called first."""
    script = ("import crowdface.geometry.body, scipy.linalg; from threadpoolctl import threadpool_info; "
              "print(sorted({lib['num_threads'] for lib in threadpool_info() if lib['user_api'] == 'blas'}))")
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "2"}
    done = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, check=True)
    assert done.stdout.strip().splitlines()[-1] == "[1]"


SAMPLE = """
import hashlib
import numpy as np
import scipy.linalg
from threadpoolctl import threadpool_info
print(max(lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"))  # before crowdface
from crowdface.crowd import CrowdSpec
from crowdface.pipeline import sample_crowd

spec = CrowdSpec(name="t", size=600, female_percent=50, seed=5, sampler="thesis",
                 mix={"3dfn-eur": 40, "ansur2-black": 30, "niosh2003-hispanic": 30})
crowd = sample_crowd(spec, shape_bodies=False)
print(hashlib.sha256(np.ascontiguousarray(crowd.landmarks).tobytes()).hexdigest())
"""


def test_a_thesis_crowds_faces_do_not_depend_on_the_processs_blas_threads():
    """The same request in a process of one BLAS thread and of two (a laptop and a farm node):
    the thesis solver's landmarks differed in the last bits, from what each process builds
    once on first use."""
    digests, started_on = [], []
    for threads in ("1", "2"):
        env = {**os.environ, "OPENBLAS_NUM_THREADS": threads}
        done = subprocess.run([sys.executable, "-c", SAMPLE], env=env, capture_output=True, text=True, check=True)
        started, digest = done.stdout.split()[-2:]
        started_on.append(int(started))
        digests.append(digest)
    if started_on[1] < 2:
        pytest.skip("OpenBLAS caps its threads at this machine's cores: one")
    assert digests[0] == digests[1]


def test_the_numeric_build_names_numpy_its_simd_targets_and_its_blas():
    build = numeric_build()
    assert build.startswith(f"numpy {np.__version__} (") and "no BLAS found" not in build
