from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from scipy.spatial import cKDTree

from planners.errors import MapError
from planners.grid import CellKind, distance_field
from planners.maps import load_map, read_pgm

from .conftest import PAPER_PARAMS, paper_map


def write_map(tmp_path: Path, image: np.ndarray, body: str, name: str = "m.png") -> Path:
    Image.fromarray(image.astype(np.uint8), mode="L").save(tmp_path / name)
    path = tmp_path / "map.yaml"
    path.write_text(body.replace("IMAGE", name))
    return path


CLASS_TABLE = """classes:
  - {value: 0, name: obstacle, kind: obstacle}
  - {value: 255, name: free, kind: free}
  - {value: 125, name: rough, kind: terrain}
  - {value: 200, name: animal, kind: task}
"""


def test_yaml_map_frame_classes_and_depot(tmp_path: Path) -> None:
    image = np.full((4, 6), 255)
    image[0, 5] = 0  # top-right pixel: the largest y
    image[3, 0] = 125  # bottom-left pixel: the origin cell
    image[1, 2] = 200
    path = write_map(
        tmp_path,
        image,
        "image: IMAGE\nresolution: 0.5\norigin: [10.0, -2.0, 0.0]\ndepot: [11.0, -1.0]\n" + CLASS_TABLE,
    )
    g = load_map(path)
    assert (g.width, g.height, g.resolution, g.origin, g.depot) == (6, 4, 0.5, (10.0, -2.0), (11.0, -1.0))
    assert g.classes[g.labels[3, 5]].kind is CellKind.OBSTACLE
    assert g.classes[g.labels[0, 0]].name == "rough"
    # The task pixel at row 1, column 2 has its centre at x = 10 + 2.5 * 0.5, y = -2 + 2.5 * 0.5.
    assert g.classes[int(g.labels_at([11.25, -0.75]))].name == "animal"
    assert int(g.labels_at([9.9, 0.0])) == -1


def test_distance_field_is_exact_euclidean() -> None:
    rng = np.random.default_rng(3)
    obstacles = rng.random((40, 50)) < 0.03
    d = distance_field(obstacles, 0.2)
    padded = np.pad(obstacles, 1, constant_values=True)
    oy, ox = np.nonzero(padded)
    tree = cKDTree(np.stack([ox, oy], 1) * 0.2)
    iy, ix = np.mgrid[1:41, 1:51]
    brute, _ = tree.query(np.stack([ix.ravel(), iy.ravel()], 1) * 0.2)
    np.testing.assert_allclose(d.ravel(), brute, atol=1e-9)
    assert (d[obstacles] == 0).all()


@pytest.mark.parametrize(
    ("body", "message"),
    [
        ("resolution: 0.1\n" + CLASS_TABLE, "image: missing; expected an image file name"),
        (
            "image: IMAGE\n" + CLASS_TABLE,
            "resolution: missing; expected a positive number of metres per pixel",
        ),
        (
            "image: IMAGE\nresolution: -1\n" + CLASS_TABLE,
            "resolution: expected a positive number of metres per pixel, got -1",
        ),
        (
            "image: IMAGE\nresolution: abc\n" + CLASS_TABLE,
            "resolution: expected a positive number of metres per pixel, got 'abc'",
        ),
        ("image: IMAGE\nresolution: 0.1\norigin: [0, 0, 1.0]\n" + CLASS_TABLE, "origin: expected yaw 0"),
        (
            "image: IMAGE\nresolution: 0.1\n",
            "classes: missing; expected a non-empty list of {value, name, kind}",
        ),
        (
            "image: IMAGE\nresolution: 0.1\nclasses:\n  - {value: 0, name: obstacle, kind: wall}\n",
            "classes[0].kind: expected one of 'free', 'obstacle', 'task', 'terrain', got 'wall'",
        ),
        (
            "image: IMAGE\nresolution: 0.1\nclasses:\n  - {value: 0, name: obstacle, kind: obstacle}\n",
            "[255]",
        ),
        ("image: nothere.png\nresolution: 0.1\n" + CLASS_TABLE, "image file not found"),
        ("image: IMAGE\nresolution: 0.1\ndepot: [100, 100]\n" + CLASS_TABLE, "outside the map"),
        ("image: [unclosed\n", "not valid YAML"),
    ],
)
def test_bad_yaml_maps_name_file_and_problem(tmp_path: Path, body: str, message: str) -> None:
    image = np.full((5, 5), 255)
    image[2, 2] = 0
    path = write_map(tmp_path, image, body)
    with pytest.raises(MapError) as err:
        load_map(path)
    assert str(path) in str(err.value)
    assert message in str(err.value)


def test_bad_map_paths_and_pgms(tmp_path: Path) -> None:
    with pytest.raises(MapError, match="cannot read"):
        load_map(tmp_path / "absent.yaml")
    with pytest.raises(MapError, match="needs its resolution"):
        load_map(tmp_path / "a.pgm")
    with pytest.raises(MapError, match="unknown map format"):
        load_map(tmp_path / "a.tiff")
    bad = tmp_path / "bad.pgm"
    bad.write_text("P2\n3 2\n255\n0 255 255\n255 17\n")
    with pytest.raises(MapError, match="expected 6 pixels"):
        read_pgm(bad)
    bad.write_text("P2\n2 1\n255\n0 17\n")
    with pytest.raises(MapError, match=r"pixel value\(s\) \[17\] have no class"):
        load_map(bad, resolution=0.1)
    bad.write_bytes(b"P6\n1 1\n255\n\x00\x00\x00")
    with pytest.raises(MapError, match="not a PGM"):
        read_pgm(bad)


def test_binary_and_ascii_pgm_agree(tmp_path: Path) -> None:
    image = np.array([[0, 255, 125], [200, 255, 0]], dtype=np.uint8)
    (tmp_path / "a.pgm").write_text("P2\n# comment\n3 2\n255\n" + " ".join(map(str, image.ravel())) + "\n")
    (tmp_path / "b.pgm").write_bytes(b"P5\n3 2\n255\n" + image.tobytes())
    np.testing.assert_array_equal(read_pgm(tmp_path / "a.pgm"), image)
    np.testing.assert_array_equal(read_pgm(tmp_path / "b.pgm"), image)


@pytest.mark.paper
@pytest.mark.parametrize("name", sorted(PAPER_PARAMS))
def test_paper_maps_load_with_their_frame_and_depot(name: str) -> None:
    resolution, _ = PAPER_PARAMS[name]
    g = load_map(paper_map(name), resolution=resolution)
    assert [c.name for c in g.classes] == ["obstacle", "free", "rough", "task"]
    assert g.depot is not None
    # The depot is the task pixel nearest the image top (ties: largest column): row r, column c
    # sits at x = (c + 0.5) res, y = (h - 1 - r + 0.5) res.
    raw = read_pgm(paper_map(name))
    rows, cols = np.nonzero(raw == 200)
    r = rows.min()
    c = cols[rows == r].max()
    assert g.depot == pytest.approx(((c + 0.5) * resolution, (raw.shape[0] - 1 - r + 0.5) * resolution))
    assert int(g.kind_mask(CellKind.TASK).sum()) == rows.size - 1
