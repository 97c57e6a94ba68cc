"""The BLAS thread count while fitting or playing (fenics_face.solvers.blas_threads): one
OpenBLAS thread inside, the caller's count restored after it, and a count the user set in
the environment kept."""
import pytest

from fenics_face.solvers import blas_threads


@pytest.fixture
def lib():
    lib = blas_threads.openblas()
    if lib is None:
        pytest.fail("no OpenBLAS in this process: Debian's libopenblas0-pthread is what setup.sh installs")
    return lib


def test_one_thread_inside_and_restored_after(lib, monkeypatch):
    for name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS"):
        monkeypatch.delenv(name, raising=False)
    before = lib.openblas_get_num_threads()
    lib.openblas_set_num_threads(2)
    try:
        @blas_threads.single_threaded_blas()
        def inside():
            return lib.openblas_get_num_threads()
        assert inside() == 1
        assert lib.openblas_get_num_threads() == 2
        with pytest.raises(RuntimeError):
            with blas_threads.single_threaded_blas():
                raise RuntimeError("a failure inside")
        assert lib.openblas_get_num_threads() == 2
    finally:
        lib.openblas_set_num_threads(before)


def test_a_count_set_in_the_environment_is_kept(lib, monkeypatch):
    monkeypatch.setenv("OPENBLAS_NUM_THREADS", "2")
    before = lib.openblas_get_num_threads()
    lib.openblas_set_num_threads(2)
    try:
        with blas_threads.single_threaded_blas():
            assert lib.openblas_get_num_threads() == 2
    finally:
        lib.openblas_set_num_threads(before)


def test_openmp_teams_adjust_to_idle_cores_unless_the_environment_says(monkeypatch):
    lib = blas_threads.openmp()
    if lib is None:
        pytest.fail("no GNU OpenMP runtime: Debian's CHOLMOD (libcholmod3) links libgomp")
    before = lib.omp_get_dynamic()
    try:
        monkeypatch.delenv("OMP_DYNAMIC", raising=False)
        monkeypatch.delenv("OMP_THREAD_LIMIT", raising=False)
        lib.omp_set_dynamic(0)
        assert blas_threads.openmp_dynamic_teams() and lib.omp_get_dynamic() == 1
        lib.omp_set_dynamic(0)
        monkeypatch.setenv("OMP_DYNAMIC", "false")
        assert not blas_threads.openmp_dynamic_teams() and lib.omp_get_dynamic() == 0
    finally:
        lib.omp_set_dynamic(before)
