"""The MPI tests run under ``mpirun -n 2`` (the README's test command); in a single
process they are skipped."""
import tempfile
from pathlib import Path

import pytest

from qubic_cl import parallel

HERE = Path(__file__).resolve().parent


def pytest_collection_modifyitems(config, items):
    if parallel.world().size < 2:
        skip = pytest.mark.skip(reason="MPI test: run under mpirun -n 2 (README test command)")
        for item in items:
            if HERE in Path(str(item.fspath)).resolve().parents:
                item.add_marker(skip)


@pytest.fixture
def comm():
    return parallel.world()


@pytest.fixture
def shared_tmp(comm):
    """A temporary folder every rank sees (made by rank 0, name broadcast)."""
    name = tempfile.mkdtemp(prefix="qubic_cl_mpi_") if comm.is_root else None
    path = Path(comm.bcast(name))
    yield path
    comm.barrier()
    if comm.is_root:
        import shutil
        shutil.rmtree(path, ignore_errors=True)
