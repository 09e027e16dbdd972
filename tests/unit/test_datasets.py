"""Datasets: labels.csv reading, the synthetic benchmark, SHREC'11 archive and .cla labels, the dataset CLI."""

from __future__ import annotations

import csv
import io
import os
import tarfile
from pathlib import Path

import numpy as np
import pytest
import trimesh
from click.testing import CliRunner

from cli import cli
from service.datasets import LabelledFile, read_labels, shrec11, synthetic, write_labels
from service.errors import DatasetError


def _shared_datasets() -> Path:
    env = os.environ.get("SCALESCOPE_SHARED")
    base = Path(env) if env else Path(__file__).resolve().parents[3] / "shared"
    return base / "datasets"


SHREC = _shared_datasets() / "shrec11-simplified"
needs_shrec = pytest.mark.skipif(
    not (SHREC / "shrec_16.tar.gz").is_file(),
    reason=f"shared SHREC'11 data not found at {SHREC} (set SCALESCOPE_SHARED to the folder holding datasets/)",
)


def _ground_truth() -> dict[str, str]:
    """T<id> -> class from the shared labels.csv (checked against the official .cla)."""
    with (SHREC / "labels.csv").open(newline="") as fh:
        return {Path(r["file"]).stem: r["class"] for r in csv.DictReader(fh)}


# --- labels.csv ---------------------------------------------------------------------------------------------


def _folder(tmp_path: Path, text: str, meshes=("a.off", "sub/b.off")) -> Path:
    for m in meshes:
        (tmp_path / m).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / m).write_text("OFF\n")
    (tmp_path / "labels.csv").write_text(text)
    return tmp_path


def test_read_labels_in_file_order(tmp_path):
    root = _folder(tmp_path, "file,class\nsub/b.off,cat\na.off, dog \n")
    items = read_labels(root)
    assert items == [
        LabelledFile(root.resolve() / "sub/b.off", "cat"),
        LabelledFile(root.resolve() / "a.off", "dog"),
    ]


def test_write_then_read_round_trip(tmp_path):
    _folder(tmp_path, "file,class\n")
    write_labels(tmp_path, [("a.off", "x,with comma"), ("sub/b.off", "y")])
    assert [(i.path.name, i.label) for i in read_labels(tmp_path)] == [("a.off", "x,with comma"), ("b.off", "y")]


@pytest.mark.parametrize(
    "text, message",
    [
        ("name,label\na.off,dog\n", "missing column"),
        ("file\na.off\n", "missing column"),
        ("", "missing column"),
        ("file,class\n", "no meshes"),
        ("file,class\na.off,\n", "empty"),
        ("file,class\na.off,dog\n./a.off,cat\n", "duplicate"),
        ("file,class\n/etc/passwd,dog\n", "relative"),
        ("file,class\na.off,dog\nc.off,dog\nd.off,cat\n", r"2 mesh file\(s\) not found: c.off, d.off"),
    ],
)
def test_read_labels_rejects_bad_files(tmp_path, text, message):
    with pytest.raises(DatasetError, match=message):
        read_labels(_folder(tmp_path, text))


def test_read_labels_needs_the_file_and_folder(tmp_path):
    with pytest.raises(DatasetError, match="no labels.csv"):
        read_labels(tmp_path)
    with pytest.raises(DatasetError, match="not found"):
        read_labels(tmp_path / "nope")


def test_missing_mesh_list_is_truncated(tmp_path):
    rows = "".join(f"m{i}.off,c\n" for i in range(12))
    with pytest.raises(DatasetError, match=r"12 mesh file\(s\) not found: m0.off, .*m4.off \(and 7 more\)"):
        read_labels(_folder(tmp_path, "file,class\n" + rows, meshes=()))


# --- synthetic benchmark ------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def small_synthetic(tmp_path_factory):
    out = tmp_path_factory.mktemp("synthetic")
    return out, synthetic.generate(out, n_classes=3, per_class=2, seed=7)


def test_synthetic_layout_and_labels(small_synthetic):
    out, items = small_synthetic
    assert [i.label for i in items] == ["class00"] * 2 + ["class01"] * 2 + ["class02"] * 2
    assert read_labels(out) == items
    assert all(i.path.suffix == ".off" and i.path.parent == out.resolve() / "meshes" for i in items)


def test_synthetic_meshes_are_watertight_and_sized(small_synthetic):
    _, items = small_synthetic
    for item in items:
        mesh = trimesh.load(item.path, process=False)
        assert 1000 <= len(mesh.vertices) <= 3000
        assert mesh.is_watertight and mesh.is_winding_consistent
        assert mesh.euler_number == 2  # a sphere: limbs and bends never tear or glue the surface
        assert mesh.volume > 0  # outward orientation survives rotations and bends
        assert np.all(mesh.area_faces > 0)


def test_synthetic_is_deterministic_and_seeded(tmp_path, small_synthetic):
    out, items = small_synthetic
    again = synthetic.generate(tmp_path / "again", n_classes=3, per_class=2, seed=7)
    assert [a.path.read_bytes() for a in again] == [b.path.read_bytes() for b in items]
    # More shapes per class add files without changing the existing ones (one random stream per shape).
    more = synthetic.generate(tmp_path / "more", n_classes=3, per_class=3, seed=7)
    assert more[0].path.read_bytes() == items[0].path.read_bytes()
    other = synthetic.generate(tmp_path / "other", n_classes=3, per_class=2, seed=8)
    assert other[0].path.read_bytes() != items[0].path.read_bytes()


def _area_normalised_edge_lengths(path: Path) -> np.ndarray:
    """Edge lengths / sqrt(area): intrinsic, so near-isometric poses (and rotation, scale) barely change them."""
    mesh = trimesh.load(path, process=False)
    return np.asarray(mesh.edges_unique_length) / np.sqrt(mesh.area)


def test_synthetic_within_class_is_near_isometric_across_classes_is_not(small_synthetic):
    _, items = small_synthetic
    # Every mesh has the icosphere's connectivity, so edge i is the same edge in all of them.
    edges = [_area_normalised_edge_lengths(i.path) for i in items]

    def distortion(i, j):
        return float(np.median(np.abs(np.log(edges[i] / edges[j]))))

    within = [distortion(0, 1), distortion(2, 3), distortion(4, 5)]
    across = [distortion(0, 2), distortion(0, 4), distortion(2, 4)]
    assert max(within) < min(across)


def test_synthetic_rejects_bad_sizes(tmp_path):
    with pytest.raises(ValueError, match="n_classes"):
        synthetic.generate(tmp_path, n_classes=1)
    with pytest.raises(ValueError, match="per_class"):
        synthetic.generate(tmp_path, per_class=0)


# --- SHREC'11 archive ---------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def fetched(tmp_path_factory):
    if not (SHREC / "shrec_16.tar.gz").is_file():
        pytest.skip(f"shared SHREC'11 archive not found under {SHREC}")
    out = tmp_path_factory.mktemp("shrec")
    return out, shrec11.fetch(out, archive=SHREC / "shrec_16.tar.gz", progress=False)


@needs_shrec
def test_fetch_labels_match_the_ground_truth_exactly(fetched):
    out, items = fetched
    truth = _ground_truth()
    assert len(items) == 600 == len(truth)
    assert {i.path.stem: i.label for i in items} == truth
    assert [int(i.path.stem[1:]) for i in items] == list(range(600))  # ordered by SHREC id
    assert {"paper", "scissor"} <= {i.label for i in items}
    assert not {"laptop", "myScissor"} & {i.label for i in items}
    assert (out / "shrec_16.tar.gz").is_file() and not list(out.glob("*.part"))
    assert all(i.path.is_file() and out.resolve() in i.path.parents for i in items)


@needs_shrec
def test_fetch_rejects_a_wrong_hash_and_leaves_nothing(tmp_path):
    bad = tmp_path / "bad.tar.gz"
    data = bytearray((SHREC / "shrec_16.tar.gz").read_bytes())
    data[-1] ^= 0xFF  # one flipped byte: still the right size, wrong hash
    bad.write_bytes(bytes(data))
    out = tmp_path / "out"
    with pytest.raises(DatasetError, match="sha256 mismatch"):
        shrec11.fetch(out, archive=bad, progress=False)
    assert not out.exists()
    existing = tmp_path / "existing"
    existing.mkdir()
    with pytest.raises(DatasetError, match="sha256 mismatch"):
        shrec11.fetch(existing, archive=bad, progress=False)
    assert list(existing.iterdir()) == []


def test_fetch_reports_network_failure_clearly(tmp_path):
    # Port 9 on localhost (discard) is closed here: a real connection refusal, no mock.
    with pytest.raises(DatasetError, match="could not download http://127.0.0.1:9/"):
        shrec11.fetch(tmp_path / "net", url="http://127.0.0.1:9/shrec_16.tar.gz", progress=False)
    assert not (tmp_path / "net").exists()


def _tar_with(tmp_path: Path, name: str, *, symlink: bool = False) -> Path:
    path = tmp_path / "evil.tar.gz"
    with tarfile.open(path, "w:gz") as tar:
        info = tarfile.TarInfo(name)
        if symlink:
            info.type, info.linkname = tarfile.SYMTYPE, "/etc/passwd"
            tar.addfile(info)
        else:
            info.size = 3
            tar.addfile(info, io.BytesIO(b"abc"))
    return path


@pytest.mark.parametrize("name, symlink", [("../escape.obj", False), ("/abs.obj", False),
                                           ("shrec_16/a/../../x", False), ("shrec_16/link", True)])
def test_unpack_rejects_unsafe_members(tmp_path, name, symlink):
    archive = _tar_with(tmp_path, name, symlink=symlink)
    target = tmp_path / "target"
    target.mkdir()
    with pytest.raises(DatasetError, match="unsafe|link"):
        shrec11._unpack(archive, target)
    assert list(target.iterdir()) == [] and not (tmp_path / "escape.obj").exists()


# --- SHREC'11 .cla ------------------------------------------------------------------------------------------


@needs_shrec
def test_labels_from_cla_on_a_full_resolution_layout(tmp_path):
    for i in range(600):
        (tmp_path / f"T{i}.off").write_text("OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")
    items = shrec11.labels_from_cla(tmp_path, SHREC / "shrec11.cla")
    assert {i.path.stem: i.label for i in items} == _ground_truth()
    assert [i.path.name for i in items[:3]] == ["T0.off", "T1.off", "T2.off"]
    assert (tmp_path / "labels.csv").read_text().splitlines()[:2] == ["file,class", "T0.off,snake"]


@needs_shrec
def test_labels_from_cla_lists_missing_meshes(tmp_path):
    for i in range(3, 600):
        (tmp_path / f"T{i}.off").write_text("OFF\n")
    with pytest.raises(DatasetError, match=r"3 of the 600 meshes .*T0, T1, T2"):
        shrec11.labels_from_cla(tmp_path, SHREC / "shrec11.cla")
    assert not (tmp_path / "labels.csv").exists()


@pytest.mark.parametrize(
    "text, message",
    [
        ("PSB 1\n2 3\n\na 0 2\n1\n2\n\nb 0 1\n3\n", None),
        ("XYZ 1\n1 1\na 0 1\n0\n", "not a PSB"),
        ("PSB 1\n2 3\n\na 0 2\n1\n2\n", "header announces 2 classes"),
        ("PSB 1\n1 3\n\na 0 3\n1\n2\n", "announces 3 models but lists 2"),
        ("PSB 1\n2 2\na 0 1\n1\nb 0 1\n1\n", "both"),
        ("PSB 1\n1 1\na 0 1\nx\n", "model id"),
    ],
)
def test_parse_cla(tmp_path, text, message):
    path = tmp_path / "t.cla"
    path.write_text(text)
    if message is None:
        assert shrec11.parse_cla(path) == {1: "a", 2: "a", 3: "b"}
    else:
        with pytest.raises(DatasetError, match=message):
            shrec11.parse_cla(path)


# --- CLI ----------------------------------------------------------------------------------------------------


def test_cli_synthetic(tmp_path):
    result = CliRunner().invoke(cli, ["dataset", "synthetic", str(tmp_path / "s"), "--classes", "2",
                                      "--per-class", "2", "--seed", "3"])
    assert result.exit_code == 0, result.output
    assert "4 meshes in 2 classes" in result.output
    assert len(read_labels(tmp_path / "s")) == 4


@needs_shrec
def test_cli_fetch_shrec11_from_archive(tmp_path):
    result = CliRunner().invoke(cli, ["dataset", "fetch", "shrec11", str(tmp_path / "shrec"),
                                      "--archive", str(SHREC / "shrec_16.tar.gz"), "--no-progress"])
    assert result.exit_code == 0, result.output
    assert "600 meshes in 30 classes" in result.output
    assert {i.path.stem: i.label for i in read_labels(tmp_path / "shrec")} == _ground_truth()


@needs_shrec
def test_cli_labels_from_cla(tmp_path):
    for i in range(600):
        (tmp_path / f"T{i}.off").write_text("OFF\n")
    result = CliRunner().invoke(cli, ["dataset", "labels", str(tmp_path), "--cla", str(SHREC / "shrec11.cla")])
    assert result.exit_code == 0, result.output
    assert "600 meshes in 30 classes" in result.output


def test_cli_labels_error_is_a_dataset_error(tmp_path):
    cla = tmp_path / "bad.cla"
    cla.write_text("not a cla\n")
    result = CliRunner().invoke(cli, ["dataset", "labels", str(tmp_path), "--cla", str(cla)])
    assert result.exit_code != 0
    assert isinstance(result.exception, DatasetError)
