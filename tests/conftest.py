"""Shared fixtures: Anny bodies (built once per session), the shipped test clips, the shared data
folder, Bandai BVH files.

Anny's model data is cached (``$ANNY_CACHE_DIR`` or ``~/.cache/primocap/anny``); the first
construction on a fresh machine builds it (about a minute), later ones load it in seconds.
"""

from __future__ import annotations

import lzma
import shutil
import tarfile
from pathlib import Path

import pytest
import torch

torch.set_num_threads(1)

TEST_DATA = Path(__file__).resolve().parent / "data"
SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
BANDAI_TAR = "bandai-namco/bandai-namco-bvh.tar.xz"

#: Bandai Namco members extracted for the tests: three styles of dataset 1 (train, val and
#: test splits) and the first file of dataset 2. Dataset 1's 174 members come first in the
#: archive, so streaming stops after member 175 (well under a second of xz decoding).
BANDAI_MEMBERS = {
    "dataset-1_kick_normal_001.bvh": "Bandai-Namco-Research-Motiondataset-1/data/dataset-1_kick_normal_001.bvh",
    "dataset-1_run_chimpira_001.bvh": "Bandai-Namco-Research-Motiondataset-1/data/dataset-1_run_chimpira_001.bvh",
    "dataset-1_walk_happy_001.bvh": "Bandai-Namco-Research-Motiondataset-1/data/dataset-1_walk_happy_001.bvh",
    "dataset-2_raise-up-both-hands_active_001.bvh": (
        "Bandai-Namco-Research-Motiondataset-2/data/dataset-2_raise-up-both-hands_active_001.bvh"
    ),
}


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The project's shared data folder (``../shared/data`` beside the repository)."""
    path = SHARED_DATA
    if not path.is_dir():
        pytest.skip(f"shared data folder not found: {path}")
    return path


@pytest.fixture(scope="session")
def cmu_dev(tmp_path_factory) -> Path:
    """Folder with the development BVH clips 01_01.bvh, 01_03.bvh and Boxing_Toes.bvh (the copies
    this repository ships: ``tests/data/cmu-dev/*.bvh.xz`` and the sample clip)."""
    from primocap.model.shipped import ASSETS

    out = tmp_path_factory.mktemp("cmu-dev")
    for xz in sorted(TEST_DATA.glob("cmu-dev/*.bvh.xz")):
        (out / xz.stem).write_bytes(lzma.decompress(xz.read_bytes()))
    shutil.copyfile(ASSETS / "samples" / "01_03.bvh", out / "01_03.bvh")
    return out


@pytest.fixture(scope="session")
def anny_decimated():
    from primocap.body.anny import AnnyBody

    return AnnyBody("decimated")


@pytest.fixture(scope="session")
def anny_full():
    from primocap.body.anny import AnnyBody

    return AnnyBody("full")


@pytest.fixture(scope="session")
def bandai_files(shared_data, tmp_path_factory) -> dict[str, Path]:
    """{file name: extracted path} for :data:`BANDAI_MEMBERS` (streamed from the archive)."""
    tar = shared_data / BANDAI_TAR
    if not tar.is_file():
        pytest.skip(f"Bandai Namco archive not found: {tar}")
    out = tmp_path_factory.mktemp("bandai")
    wanted = {member: name for name, member in BANDAI_MEMBERS.items()}
    found: dict[str, Path] = {}
    with tarfile.open(tar, mode="r|xz") as tf:  # a stream: members in archive order, stop early
        for member in tf:
            if member.name in wanted and member.isfile():
                dest = out / wanted[member.name]
                dest.write_bytes(tf.extractfile(member).read())
                found[wanted[member.name]] = dest
                if len(found) == len(wanted):
                    break
    missing = sorted(set(BANDAI_MEMBERS) - set(found))
    assert not missing, f"members missing from {tar}: {missing}"
    return dict(sorted(found.items()))


@pytest.fixture(scope="session")
def sliding_body(anny_decimated):
    """``f(T, x1)`` -> (T, V, 3) numpy vertices of the decimated Anny in its rest pose sliding
    along +X from 0 to ``x1`` metres over T frames (a moving body for render/viewer tests)."""

    def make(T: int, x1: float):
        tr = torch.zeros(T, 3)
        tr[:, 0] = torch.linspace(0, x1, T)
        with torch.no_grad():
            return anny_decimated(torch.zeros(6), anny_decimated.identity_pose(T), tr).vertices.numpy()

    return make


@pytest.fixture(scope="session")
def sample_cache(tmp_path_factory) -> Path:
    """A motion cache of the shipped sample clip (no shared data needed), split "train"."""
    from primocap.data.prepare import prepare_cache
    from primocap.model.shipped import ASSETS

    root = tmp_path_factory.mktemp("sample-cache")
    return prepare_cache([ASSETS / "samples" / "01_03.bvh"], root / "cache", workers=1)
