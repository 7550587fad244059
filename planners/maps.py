"""Load maps: ROS map_server-style YAML with a class table, and the CHORAL paper's PGM maps."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import yaml

from .errors import MapError
from .grid import CellKind, GridClass, SemanticGrid, make_grid

#: The paper's pixel codes (``../shared/maps/README.md``): value -> class.
PAPER_CLASSES: tuple[GridClass, ...] = (
    GridClass(0, "obstacle", CellKind.OBSTACLE),
    GridClass(255, "free", CellKind.FREE),
    GridClass(125, "rough", CellKind.TERRAIN),
    GridClass(80, "rough", CellKind.TERRAIN),
    GridClass(200, "task", CellKind.TASK),
)

_PNM_TOKEN = re.compile(rb"(#[^\n]*\n)|(\S+)")


def read_pgm(path: Path) -> npt.NDArray[np.uint8]:
    """Read an 8-bit ASCII (P2) or binary (P5) PGM image, top row first."""
    try:
        data = path.read_bytes()
    except OSError as e:
        raise MapError(f"{path}: cannot read the image: {e.strerror or e}") from e
    magic = data[:2]
    if magic not in (b"P2", b"P5"):
        raise MapError(f"{path}: not a PGM image (expected magic P2 or P5, got {magic!r})")
    header: list[int] = []
    pos = 2
    while len(header) < 3:
        m = _PNM_TOKEN.search(data, pos)
        if m is None:
            raise MapError(f"{path}: truncated PGM header")
        pos = m.end()
        if m.group(2) is not None:
            try:
                header.append(int(m.group(2)))
            except ValueError:
                raise MapError(f"{path}: bad PGM header field {m.group(2)!r}") from None
    width, height, maxval = header
    if width <= 0 or height <= 0 or not 0 < maxval < 256:
        raise MapError(f"{path}: expected an 8-bit PGM, got {width}x{height} with maxval {maxval}")
    n = width * height
    if magic == b"P5":
        if len(data) < pos + 1 + n:
            raise MapError(f"{path}: expected {n} pixels, the file is shorter")
        return np.frombuffer(data, dtype=np.uint8, count=n, offset=pos + 1).reshape(height, width).copy()
    body = re.sub(rb"#[^\n]*", b"", data[pos:])
    try:
        values = np.array(body.split(), dtype=np.int64)
    except ValueError:
        raise MapError(f"{path}: non-numeric pixel value in the PGM body") from None
    if values.size != n:
        raise MapError(f"{path}: expected {n} pixels ({width}x{height}), found {values.size}")
    if values.min() < 0 or values.max() > maxval:
        raise MapError(f"{path}: pixel values must lie in 0..{maxval}")
    return values.astype(np.uint8).reshape(height, width)


def read_image(path: Path) -> npt.NDArray[np.uint8]:
    """Read an 8-bit single-channel image (PGM, PNG, ...), top row first."""
    if path.suffix.lower() == ".pgm":
        return read_pgm(path)
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            if im.mode not in ("L", "P"):
                raise MapError(f"{path}: expected an 8-bit single-channel image, got mode {im.mode}")
            return np.asarray(im, dtype=np.uint8).copy()
    except FileNotFoundError:
        raise MapError(f"{path}: image file not found") from None
    except (UnidentifiedImageError, OSError) as e:
        raise MapError(f"{path}: cannot read the image: {e}") from e


def labels_from_values(
    image: npt.NDArray[np.uint8], classes: tuple[GridClass, ...], source: str
) -> tuple[npt.NDArray[np.uint8], tuple[GridClass, ...]]:
    """Map pixel values to class indices; classes sharing a name become one class."""
    unique: list[GridClass] = []
    lut = np.full(256, -1, dtype=np.int16)
    for c in classes:
        idx = next((i for i, u in enumerate(unique) if u.name == c.name), None)
        if idx is None:
            unique.append(c)
            idx = len(unique) - 1
        elif unique[idx].kind != c.kind:
            raise MapError(f"{source}: class {c.name!r} is given two kinds")
        lut[c.value] = idx
    mapped = lut[image]
    if (mapped < 0).any():
        missing = sorted(set(np.unique(image[mapped < 0]).tolist()))
        row, col = np.argwhere(mapped < 0)[0]
        raise MapError(
            f"{source}: pixel value(s) {missing} have no class in the class table "
            f"(first at row {row}, column {col})"
        )
    return np.flipud(mapped).astype(np.uint8), tuple(unique)


def paper_depot_cell(image: npt.NDArray[np.uint8]) -> tuple[int, int] | None:
    """The paper's depot rule: the task pixel with the smallest row; ties, the largest column."""
    rows, cols = np.nonzero(image == 200)
    if rows.size == 0:
        return None
    top = rows.min()
    return int(top), int(cols[rows == top].max())


def load_paper_map(path: Path, resolution: float) -> SemanticGrid:
    """A paper PGM map: its pixel codes, the map_server frame, and its depot rule.

    The depot pixel becomes free ground and the grid's ``depot``: it is where the
    team starts, not a task to visit.
    """
    image = read_pgm(path)
    depot_cell = paper_depot_cell(image)
    labels, classes = labels_from_values(image, PAPER_CLASSES, str(path))
    depot = None
    if depot_cell is not None:
        row, col = depot_cell
        iy = image.shape[0] - 1 - row
        labels = labels.copy()
        labels[iy, col] = next(i for i, c in enumerate(classes) if c.kind == CellKind.FREE)
        depot = ((col + 0.5) * resolution, (iy + 0.5) * resolution)
    return make_grid(labels, classes, resolution=resolution, depot=depot, source=str(path))


def _field(doc: dict[str, Any], key: str, source: str) -> Any:
    if key not in doc:
        raise MapError(f"{source}: missing field {key!r}")
    return doc[key]


def _number(value: Any, what: str, source: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not np.isfinite(value):
        raise MapError(f"{source}: field {what!r} must be a number, got {value!r}")
    return float(value)


def _point(value: Any, what: str, source: str, size: tuple[int, ...] = (2,)) -> list[float]:
    if not isinstance(value, list | tuple) or len(value) not in size:
        raise MapError(f"{source}: field {what!r} must be a list of {size[0]} numbers, got {value!r}")
    return [_number(v, what, source) for v in value]


def parse_classes(raw: Any, source: str) -> tuple[GridClass, ...]:
    if not isinstance(raw, list) or not raw:
        raise MapError(f"{source}: field 'classes' must be a non-empty list of {{value, name, kind}}")
    kinds = {k.value: k for k in CellKind}
    out: list[GridClass] = []
    seen: set[int] = set()
    for i, entry in enumerate(raw):
        where = f"classes[{i}]"
        if not isinstance(entry, dict):
            raise MapError(f"{source}: {where} must be a mapping with value, name and kind")
        value = entry.get("value")
        if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= 255:
            raise MapError(f"{source}: {where}.value must be an integer 0..255, got {value!r}")
        if value in seen:
            raise MapError(f"{source}: {where}.value {value} appears twice in the class table")
        seen.add(value)
        name = entry.get("name")
        if not isinstance(name, str) or not name:
            raise MapError(f"{source}: {where}.name must be a non-empty string, got {name!r}")
        kind = entry.get("kind")
        if kind not in kinds:
            raise MapError(f"{source}: {where}.kind must be one of {sorted(kinds)}, got {kind!r}")
        out.append(GridClass(value, name, kinds[kind]))
    return tuple(out)


def load_yaml_map(path: Path) -> SemanticGrid:
    """A ROS map_server-style YAML whose image holds class values, with a class table."""
    source = str(path)
    try:
        doc = yaml.safe_load(path.read_text())
    except OSError as e:
        raise MapError(f"{source}: cannot read the map file: {e.strerror or e}") from e
    except yaml.YAMLError as e:
        raise MapError(f"{source}: not valid YAML: {e}") from e
    if not isinstance(doc, dict):
        raise MapError(f"{source}: expected a mapping with image, resolution, origin and classes")
    image_name = _field(doc, "image", source)
    if not isinstance(image_name, str) or not image_name:
        raise MapError(f"{source}: field 'image' must be a file name, got {image_name!r}")
    resolution = _number(_field(doc, "resolution", source), "resolution", source)
    if resolution <= 0:
        raise MapError(f"{source}: field 'resolution' must be positive, got {resolution}")
    origin = _point(doc.get("origin", [0.0, 0.0, 0.0]), "origin", source, size=(3, 2))
    if len(origin) == 3 and origin[2] != 0.0:
        raise MapError(f"{source}: field 'origin' yaw must be 0 (rotated maps are not supported)")
    classes = parse_classes(_field(doc, "classes", source), source)
    depot_raw = doc.get("depot")
    depot = None
    if depot_raw is not None:
        dx, dy = _point(depot_raw, "depot", source)
        depot = (dx, dy)
    try:
        image = read_image((path.parent / image_name).resolve())
    except MapError as e:
        raise MapError(f"{source}: field 'image' {image_name!r}: {e}") from e
    labels, merged = labels_from_values(image, classes, f"{source} (image {image_name})")
    grid = make_grid(
        labels, merged, resolution=resolution, origin=(origin[0], origin[1]), depot=depot, source=source
    )
    if depot is not None and not grid.cells_of(depot)[2]:
        raise MapError(f"{source}: field 'depot' {list(depot)} lies outside the map")
    return grid


def load_map(path: str | Path, *, resolution: float | None = None) -> SemanticGrid:
    """Load a map file: ``.yaml``/``.yml`` (class table) or a paper ``.pgm`` (needs ``resolution``)."""
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix in (".yaml", ".yml"):
        if resolution is not None:
            raise MapError(f"{p}: a YAML map carries its own resolution; do not pass one")
        return load_yaml_map(p)
    if suffix == ".pgm":
        if resolution is None:
            raise MapError(f"{p}: a paper PGM map needs its resolution (metres per pixel)")
        if not (np.isfinite(resolution) and resolution > 0):
            raise MapError(f"{p}: resolution must be positive, got {resolution}")
        return load_paper_map(p, resolution)
    raise MapError(f"{p}: unknown map format {suffix!r} (expected .yaml, .yml or .pgm)")


def save_map(grid: SemanticGrid, directory: str | Path, *, name: str = "map") -> Path:
    """Write ``grid`` as ``DIR/NAME.yaml`` + ``DIR/NAME.png`` with its class table; returns the YAML path.

    The image holds each cell's class value, top row first (the map_server convention), so
    :func:`load_map` reads back the same labels, resolution, origin, classes and depot.
    """
    from PIL import Image

    out = Path(directory)
    values = [c.value for c in grid.classes]
    if len(set(values)) != len(values):
        raise MapError(f"{grid.source}: class values must be unique to write the map, got {values}")
    lut = np.array(values, dtype=np.uint8)
    try:
        out.mkdir(parents=True, exist_ok=True)
        image_path = out / f"{name}.png"
        Image.fromarray(np.ascontiguousarray(np.flipud(lut[grid.labels]))).save(image_path)
        doc: dict[str, Any] = {
            "image": image_path.name,
            "resolution": float(grid.resolution),
            "origin": [float(grid.origin[0]), float(grid.origin[1]), 0.0],
            "classes": [{"value": c.value, "name": c.name, "kind": c.kind.value} for c in grid.classes],
        }
        if grid.depot is not None:
            doc["depot"] = [float(grid.depot[0]), float(grid.depot[1])]
        yaml_path = out / f"{name}.yaml"
        yaml_path.write_text(yaml.safe_dump(doc, sort_keys=False))
    except OSError as e:
        raise MapError(f"{out}: cannot write the map: {e.strerror or e}") from e
    return yaml_path
