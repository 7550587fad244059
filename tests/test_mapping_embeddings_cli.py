"""``choral map`` makes an embedding map: per-pixel embeddings from a bag's topic, labelled by the
class text embeddings of a YAML file, as fusing the same frames directly does."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import yaml
from rosbags.rosbag2 import Writer
from rosbags.typesys import Stores, get_typestore

from choral_daemon.cli import main
from planners.mapping.collapse import CollapseParams, GridExtent, collapse
from planners.mapping.frames import Frame
from planners.mapping.voxels import VoxelMap
from planners.maps import load_map

from .conftest import CLASSES
from .test_mapping_bag import CLASS_FILE, MSGTYPE, survey_frames, survey_messages

TOPICS = "color=/cam/color,depth=/cam/depth,info=/cam/info,pose=/cam/pose,embeddings=/cam/embed"
#: Each class's text embedding (a row), in the class table's order: mixed, non-negative.
TEXT = np.array(
    [[0.9, 0.1, 0.2, 0.0], [0.1, 0.8, 0.0, 0.3], [0.3, 0.0, 0.9, 0.1], [0.0, 0.2, 0.1, 0.9]], dtype=np.float32
)


def embedding_frames() -> list[Frame]:
    """The survey's frames, their class probabilities turned into embeddings (p @ TEXT)."""
    out = []
    for f in survey_frames():
        assert f.probabilities is not None
        e = (f.probabilities @ TEXT).astype(np.float32)
        out.append(replace(f, probabilities=e))  # sent on the embeddings topic as a 32FC4 image
    return out


def test_choral_map_makes_an_embedding_map_from_a_bag(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    ts = get_typestore(Stores.ROS2_HUMBLE)
    topic_of = {
        "color": "/cam/color",
        "depth": "/cam/depth",
        "info": "/cam/info",
        "pose": "/cam/pose",
        "probs": "/cam/embed",
    }
    frames = embedding_frames()
    bag = tmp_path / "bag"
    with Writer(bag, version=9) as w:
        conns = {r: w.add_connection(t, MSGTYPE[r], typestore=ts) for r, t in topic_of.items()}
        for role, ns, raw in survey_messages(frames):
            w.write(conns[role], ns, raw)
    (tmp_path / "classes.yaml").write_text(CLASS_FILE)
    names = [c.name for c in CLASSES]
    (tmp_path / "text.yaml").write_text(yaml.safe_dump({n: TEXT[i].tolist() for i, n in enumerate(names)}))
    args = ["map", "--bag", str(bag), "--topics", TOPICS, "--classes", str(tmp_path / "classes.yaml")]
    opts = [
        "--class-embeddings",
        str(tmp_path / "text.yaml"),
        "--out",
        str(tmp_path / "map"),
        "--ground-z",
        "0.05",
    ]
    assert main([*args, *opts]) == 0
    assert "4 frames fused" in capsys.readouterr().out
    direct = VoxelMap(0.1, embedding_dim=4)
    for f in frames:
        assert f.probabilities is not None
        direct.integrate(replace(f, probabilities=None, embeddings=f.probabilities))
    expected = collapse(
        direct,
        CLASSES,
        GridExtent.around(direct),
        params=CollapseParams(ground_z=0.05),
        class_embeddings=TEXT,
    )
    got = load_map(tmp_path / "map" / "map.yaml")
    assert np.array_equal(got.labels, expected.labels)
    assert len(np.unique(got.labels)) >= 3  # free, obstacle and the task were told apart
    # A class without a text embedding is refused, naming it.
    (tmp_path / "text.yaml").write_text(
        yaml.safe_dump({n: TEXT[i].tolist() for i, n in enumerate(names[:3])})
    )
    assert main([*args, *opts]) == 2
    assert f"missing: ['{names[3]}']" in capsys.readouterr().err
