"""Load maps: ROS map_server-style YAML with a class table, and the CHORAL paper's PGM maps."""

from __future__ import annotations

import base64
import binascii
import io
import zlib
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import numpy.typing as npt
import yaml
from pydantic import AfterValidator, Field, TypeAdapter

from .errors import MapError
from .files import MAX_IMAGE_FILE, FileProblem, read_bytes, read_text
from .grid import CellKind, GridClass, SemanticGrid, make_grid
from .schema import FILE_CONFIG, Problem, report, validate

#: The paper's pixel codes (``../shared/maps/README.md``): value -> class.
PAPER_CLASSES: tuple[GridClass, ...] = (
    GridClass(0, "obstacle", CellKind.OBSTACLE),
    GridClass(255, "free", CellKind.FREE),
    GridClass(125, "rough", CellKind.TERRAIN),
    GridClass(80, "rough", CellKind.TERRAIN),
    GridClass(200, "task", CellKind.TASK),
)

#: Largest map image, in pixels (a 10 km x 10 km map at 1 m; Pillow's own limit is larger).
MAX_MAP_PIXELS = 100_000_000


def _decode_image(path: Path, data: bytes, *, pgm: bool) -> npt.NDArray[np.uint8]:
    """An 8-bit single-channel image from its file's bytes, top row first."""
    from PIL import Image, UnidentifiedImageError

    if pgm and data[:2] not in (b"P2", b"P5"):
        raise MapError(f"{path}: not a PGM image (expected magic P2 or P5, got {data[:2]!r})")
    width = height = 0
    try:
        with Image.open(io.BytesIO(data)) as im:
            width, height = im.size
            if width * height > MAX_MAP_PIXELS:
                raise MapError(
                    f"{path}: {width}x{height} pixels, more than the {MAX_MAP_PIXELS:,} a map may have"
                )
            if im.mode not in ("L", "P"):
                raise MapError(f"{path}: expected an 8-bit single-channel image, got mode {im.mode}")
            image = np.asarray(im, dtype=np.uint8).copy()
    except MapError:
        raise
    except (UnidentifiedImageError, Image.DecompressionBombError) as e:
        raise MapError(f"{path}: cannot read the image: {e}") from e
    except (OSError, ValueError, SyntaxError, EOFError) as e:  # Pillow's truncated or malformed data
        if "truncated" in str(e) or "not enough image data" in str(e):
            raise MapError(
                f"{path}: expected {width * height} pixels ({width}x{height}), the file has fewer"
            ) from e
        raise MapError(f"{path}: cannot read the image: {e}") from e
    if image.shape != (height, width):
        raise MapError(f"{path}: expected {width}x{height} pixels, got an array of shape {image.shape}")
    return image


def _image_bytes(path: Path) -> bytes:
    try:
        return read_bytes(path, limit=MAX_IMAGE_FILE)
    except FileProblem as e:
        if not path.exists():
            raise MapError(f"{path}: image file not found") from None
        raise MapError(str(e)) from None


def read_pgm(path: Path) -> npt.NDArray[np.uint8]:
    """Read an 8-bit ASCII (P2) or binary (P5) PGM image, top row first (through Pillow; a
    ``maxval`` under 255 is scaled to 0..255, as PGM defines it)."""
    try:
        data = read_bytes(path, limit=MAX_IMAGE_FILE)
    except FileProblem as e:
        raise MapError(str(e)) from None
    return _decode_image(path, data, pgm=True)


def read_image(path: Path) -> npt.NDArray[np.uint8]:
    """Read an 8-bit single-channel image (PGM, PNG, ...), top row first."""
    if path.suffix.lower() == ".pgm":
        return read_pgm(path)
    return _decode_image(path, _image_bytes(path), pgm=False)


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


class _Invalid(ValueError):
    """A class table entry's ``field`` is not what was ``expected`` (reported at that key)."""

    def __init__(self, field: str, expected: str) -> None:
        super().__init__(f"{field}: expected {expected}")
        self.field = field
        self.expected = expected


def _class_entry(entry: GridClass) -> GridClass:
    if not 0 <= entry.value <= 255:
        raise _Invalid("value", f"a pixel value in 0..255, got {entry.value}")
    if not entry.name:
        raise _Invalid("name", "a non-empty string")
    return entry


#: A class table: ``{value, name, kind}`` entries, a pixel value each.
ClassTable = Annotated[
    tuple[Annotated[GridClass, AfterValidator(_class_entry)], ...],
    Field(min_length=1, description="a non-empty list of {value, name, kind}"),
]


@dataclass(frozen=True, slots=True)
class MapFile:
    """A map YAML: map_server's ``image``, ``resolution`` and ``origin``, a class table, a depot.

    The image holds class values, read as they are: map_server's ``mode``, ``negate``,
    ``occupied_thresh`` and ``free_thresh`` are accepted (map_server files carry them) and
    change nothing.
    """

    __pydantic_config__ = FILE_CONFIG

    image: Annotated[str, Field(min_length=1, description="an image file name, relative to the YAML")]
    resolution: Annotated[float, Field(gt=0, description="a positive number of metres per pixel")]
    classes: ClassTable
    origin: Annotated[
        tuple[float, ...], Field(min_length=2, max_length=3, description="[x, y] or [x, y, yaw] in metres")
    ] = (0.0, 0.0, 0.0)
    depot: Annotated[tuple[float, float] | None, Field(description="[x, y] in metres")] = None
    mode: Literal["trinary", "scale", "raw"] = "raw"
    negate: Literal[0, 1] = 0
    occupied_thresh: Annotated[float, Field(ge=0, le=1)] = 0.65
    free_thresh: Annotated[float, Field(ge=0, le=1)] = 0.196


MAP_SCHEMA = TypeAdapter(MapFile)
CLASS_TABLE_SCHEMA: TypeAdapter[tuple[GridClass, ...]] = TypeAdapter(ClassTable)


def _unique_values(classes: tuple[GridClass, ...], problems: list[Problem]) -> None:
    first: dict[int, int] = {}
    for i, c in enumerate(classes):
        j = first.setdefault(c.value, i)
        if j != i:
            problems.append(Problem(("classes", i, "value"), f"{c.value} is classes[{j}]'s value already"))


def parse_classes(raw: Any, source: str) -> tuple[GridClass, ...]:
    """A class table (the ``classes`` list of a map YAML) read through the map schema."""
    problems: list[Problem] = []
    classes = validate(CLASS_TABLE_SCHEMA, raw, problems, prefix=("classes",), table="a mapping")
    if classes is not None:
        _unique_values(classes, problems)
    if classes is None or problems:
        raise MapError(report(source, problems))
    return classes


class _PlainLoader(yaml.SafeLoader):
    """PyYAML's safe loader without anchors and aliases: a map file has no use for them, and a
    few nested aliases expand to billions of values."""

    def compose_node(self, parent: Any, index: Any) -> Any:
        if self.check_event(yaml.AliasEvent):
            event = self.peek_event()  # type: ignore[no-untyped-call]
            raise yaml.composer.ComposerError(
                None, None, "aliases (*name) are not allowed in a map file", event.start_mark
            )
        return super().compose_node(parent, index)


def load_yaml_map(path: Path) -> SemanticGrid:
    """A ROS map_server-style YAML whose image holds class values, with a class table."""
    source = str(path)
    try:
        doc = yaml.load(read_text(path), Loader=_PlainLoader)
    except FileProblem as e:
        raise MapError(str(e).replace(": cannot read:", ": cannot read the map file:")) from None
    except yaml.YAMLError as e:
        raise MapError(f"{source}: not valid YAML: {e}") from e
    except RecursionError:
        raise MapError(f"{source}: nested too deeply") from None
    problems: list[Problem] = []
    spec = validate(MAP_SCHEMA, doc, problems, table="a mapping")
    if spec is not None:
        _unique_values(spec.classes, problems)
        if len(spec.origin) == 3 and spec.origin[2] != 0.0:
            problems.append(Problem(("origin",), "expected yaw 0: rotated maps are not supported"))
    if spec is None or problems:
        raise MapError(report(source, problems))
    try:
        image = read_image((path.parent / spec.image).resolve())
    except MapError as e:
        raise MapError(f"{source}: image: {e}") from e
    labels, merged = labels_from_values(image, spec.classes, f"{source} (image {spec.image})")
    origin = (spec.origin[0], spec.origin[1])
    grid = make_grid(
        labels, merged, resolution=spec.resolution, origin=origin, depot=spec.depot, source=source
    )
    if spec.depot is not None and not grid.cells_of(spec.depot)[2]:
        raise MapError(f"{source}: depot: {list(spec.depot)} lies outside the map")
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


@dataclass(frozen=True, slots=True)
class MapPayload:
    """A map sent whole in a request: its label raster (indices into ``classes``, row 0 at
    ``origin``'s side, zlib-compressed and base64-encoded) and what :func:`make_grid` needs."""

    __pydantic_config__ = FILE_CONFIG

    height: Annotated[int, Field(gt=0, description="a positive number of rows")]
    width: Annotated[int, Field(gt=0, description="a positive number of columns")]
    resolution: Annotated[float, Field(gt=0, description="a positive number of metres per cell")]
    origin: Annotated[tuple[float, float], Field(description="[x, y] in metres")]
    classes: ClassTable
    labels: Annotated[str, Field(min_length=1, description="the labels, zlib-compressed, base64")]
    depot: Annotated[tuple[float, float] | None, Field(description="[x, y] in metres")] = None


PAYLOAD_SCHEMA = TypeAdapter(MapPayload)


def map_payload(grid: SemanticGrid) -> dict[str, Any]:
    """``grid`` as a :class:`MapPayload` document (JSON-ready)."""
    packed = zlib.compress(np.ascontiguousarray(grid.labels, dtype=np.uint8).tobytes(), 6)
    doc: dict[str, Any] = {
        "height": grid.height,
        "width": grid.width,
        "resolution": float(grid.resolution),
        "origin": [float(grid.origin[0]), float(grid.origin[1])],
        "classes": [{"value": c.value, "name": c.name, "kind": c.kind.value} for c in grid.classes],
        "labels": base64.b64encode(packed).decode("ascii"),
    }
    if grid.depot is not None:
        doc["depot"] = [float(grid.depot[0]), float(grid.depot[1])]
    return doc


def grid_from_payload(doc: object, source: str) -> SemanticGrid:
    """The map a :class:`MapPayload` document describes (its distance field computed);
    :class:`MapError` naming ``source`` and the field for anything else."""
    problems: list[Problem] = []
    p = validate(PAYLOAD_SCHEMA, doc, problems, table="an object")
    if p is not None:
        _unique_values(p.classes, problems)
    if p is None or problems:
        raise MapError(report(source, problems))
    cells = p.height * p.width
    if cells > MAX_MAP_PIXELS:
        raise MapError(f"{source}: height x width: at most {MAX_MAP_PIXELS} cells, got {cells}")
    try:
        packed = base64.b64decode(p.labels, validate=True)
    except binascii.Error:
        raise MapError(f"{source}: labels: expected base64 text") from None
    unpack = zlib.decompressobj()
    try:
        raw = unpack.decompress(packed, cells + 1)  # never more than the raster can hold
    except zlib.error as e:
        raise MapError(f"{source}: labels: expected zlib-compressed bytes: {e}") from None
    if len(raw) != cells or not unpack.eof:
        got = f"{len(raw)}" if unpack.eof else f"more than {cells}"
        raise MapError(f"{source}: labels: expected {p.height} x {p.width} = {cells} cells, got {got}")
    labels = np.frombuffer(raw, dtype=np.uint8).reshape(p.height, p.width).copy()
    grid = make_grid(
        labels, p.classes, resolution=p.resolution, origin=p.origin, depot=p.depot, source=source
    )
    if p.depot is not None and not grid.cells_of(p.depot)[2]:
        raise MapError(f"{source}: depot: {list(p.depot)} lies outside the map")
    return grid


def updated_map(old: SemanticGrid, update: SemanticGrid, source: str) -> tuple[SemanticGrid, int]:
    """``old`` with the cells ``update`` covers replaced by its own (a survey update of all or
    part of a map), and how many cells changed. The update lies on ``old``'s cells: the same
    resolution and class table, its origin on a cell corner, within ``old``'s extent;
    :class:`MapError` naming ``source`` and what differs otherwise, or when no cell changes."""
    res = old.resolution
    if not np.isclose(update.resolution, res, rtol=1e-9, atol=0.0):
        raise MapError(f"{source}: resolution {update.resolution} m; the mission's map has {res} m")
    if update.classes != old.classes:

        def table(classes: tuple[GridClass, ...]) -> str:
            return ", ".join(f"{c.value} {c.name} ({c.kind.value})" for c in classes)

        theirs, ours = table(update.classes), table(old.classes)
        raise MapError(f"{source}: another class table: {theirs}; the mission's map has {ours}")
    at = (np.asarray(update.origin) - np.asarray(old.origin)) / res
    cell = np.round(at)
    if not np.allclose(at, cell, rtol=0.0, atol=1e-6):
        raise MapError(
            f"{source}: origin {list(update.origin)} is not on a cell corner of the mission's map "
            f"(origin {list(old.origin)}, {res} m cells)"
        )
    ox, oy = int(cell[0]), int(cell[1])
    if ox < 0 or oy < 0 or ox + update.width > old.width or oy + update.height > old.height:
        raise MapError(
            f"{source}: {update.width} x {update.height} cells (columns x rows) from column {ox}, row {oy} "
            f"reach beyond the mission's map of {old.width} x {old.height} cells"
        )
    window = (slice(oy, oy + update.height), slice(ox, ox + update.width))
    changed = int((old.labels[window] != update.labels).sum())
    if changed == 0:
        raise MapError(f"{source}: changes no cell of the mission's map")
    if update.labels.shape == old.labels.shape:  # the whole map: its distance field is the one
        return replace(update, resolution=res, origin=old.origin, depot=old.depot, source=source), changed
    labels = old.labels.copy()
    labels[window] = update.labels
    grid = make_grid(labels, old.classes, resolution=res, origin=old.origin, depot=old.depot, source=source)
    return grid, changed
