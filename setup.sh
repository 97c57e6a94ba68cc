#!/usr/bin/env bash
# fenics-face set-up, then run the demo or the tests.
#
#   bash setup.sh demo   # set up, then: python demos/smile.py
#   bash setup.sh test   # set up, then: ruff check, pytest (a worker per core), and the model and solver
#                        # tests again under mpirun -n 2 (MPI_TESTS below; skipped without mpirun)
#   bash setup.sh test ARGS   # set up, then: pytest ARGS (serial only)
#   bash setup.sh        # set up only
#
# Set-up is idempotent: it installs only what is missing.
#  1. Debian packages (apt, with sudo when not root): FEniCSx 0.5.2 (python3-dolfinx-real,
#     which brings ufl, basix, ffcx, petsc4py, mpi4py and MUMPS), gmsh, meshio, h5py, scipy,
#     matplotlib, tqdm, python3-venv, and libopenblas0-pthread (without it PETSc/MUMPS run on
#     the reference BLAS and factorizations are ~3x slower).
#  2. A virtual environment .venv made from /usr/bin/python3 with --system-site-packages
#     (Debian's dolfinx lives in /usr/lib/python3/dist-packages).
#  3. fenics-face installed editable into .venv with its test extras (pytest, pytest-xdist,
#     scikit-fem, ruff) from PyPI.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")"

APT_PACKAGES="python3-dolfinx-real python3-gmsh python3-meshio python3-h5py python3-scipy \
python3-matplotlib python3-tqdm python3-mpmath python3-venv python3-pip libopenblas0-pthread"

sudo_cmd=""
if [ "$(id -u)" -ne 0 ]; then sudo_cmd="sudo"; fi

missing=""
for p in $APT_PACKAGES; do
  if ! dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed"; then
    missing="$missing $p"
  fi
done
if [ -n "$missing" ]; then
  echo "setup: installing Debian packages:$missing"
  $sudo_cmd apt-get update -q
  DEBIAN_FRONTEND=noninteractive $sudo_cmd apt-get install -y -q --no-install-recommends $missing
fi

if [ ! -x .venv/bin/python ]; then
  echo "setup: creating .venv from /usr/bin/python3 (with system site packages)"
  /usr/bin/python3 -m venv --system-site-packages .venv
fi
if ! .venv/bin/python -c "import fenics_face, fenics_face.forms, pytest, xdist, skfem, pxr, ruff, ipctk, tqdm" 2>/dev/null; then
  echo "setup: installing fenics-face (editable) with test extras into .venv"
  .venv/bin/python -m pip install -q -e '.[test]'
fi
.venv/bin/python -c "import dolfinx; assert dolfinx.__version__.startswith('0.5'), dolfinx.__version__"

# The model and solver tests, the optimizer's distributed maps and the distributed playback,
# written for any number of ranks (DOLFINx's CI runs its tests the same way).
MPI_TESTS="tests/fem tests/solvers tests/optimize/test_distributed_maps.py tests/optimize/test_target_groups.py tests/playback/test_distributed_playback.py"

mpi_tests() {
  local mpirun opts
  mpirun=$(command -v mpirun || true)
  if [ -z "$mpirun" ]; then echo "setup: mpirun not found; the MPI tests are skipped"; return 0; fi
  opts="-n 2"
  if "$mpirun" --version 2>&1 | grep -q "Open MPI"; then
    opts="$opts --oversubscribe"                       # CI machines may have fewer slots than ranks
    if [ "$(id -u)" -eq 0 ]; then opts="$opts --allow-run-as-root"; fi   # containers run as root
  fi
  echo "setup: mpirun $opts pytest $MPI_TESTS"
  # one thread per rank; Docker's restricted ptrace breaks Open MPI's shared-memory single
  # copy; a test that fails on one rank ends the run, and one left waiting in a collective
  # prints its stack and ends it after tests/conftest.py's MPI_TEST_TIMEOUT_S (the timeout
  # is the last guard)
  OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 OMPI_MCA_btl_vader_single_copy_mechanism=none \
    timeout 600 "$mpirun" $opts .venv/bin/python -m pytest -q -p no:cacheprovider --color=no $MPI_TESTS
}

# The same figures on every x86-64 CPU with AVX2: OpenBLAS picks its kernels by the CPU
# (Haswell ones on AMD Zen 1-5 and Intel Haswell-Comet Lake, AVX-512 ones on Intel Skylake-X
# and later), and they round differently; pin the Haswell ones unless the user chose.
if [ -z "${OPENBLAS_CORETYPE:-}" ] && grep -qw avx2 /proc/cpuinfo 2>/dev/null && grep -qw fma /proc/cpuinfo; then
  export OPENBLAS_CORETYPE=Haswell
fi

case "${1:-}" in
  demo) shift; exec .venv/bin/python demos/smile.py "$@" ;;
  test) shift
    if [ $# -gt 0 ]; then exec .venv/bin/python -m pytest -q "$@"; fi
    # the lint first (ruff, configured in pyproject.toml): a violation fails the run
    echo "setup: ruff check ."
    .venv/bin/python -m ruff check .
    # one worker per core (pytest-xdist), a test file's tests on one worker (they share
    # module fixtures), one BLAS thread per worker
    OPENBLAS_NUM_THREADS=1 .venv/bin/python -m pytest -q -n auto --dist loadfile
    mpi_tests ;;
  "") echo "setup: done" ;;
  *) echo "usage: bash setup.sh [demo|test] [args...]" >&2; exit 2 ;;
esac
