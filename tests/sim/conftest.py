"""Small simulated datasets shared by the simulator tests (built once per test session).

Every dataset is one short scene at a small resolution: what matters for the log-level
tests is the structure of the messages and the geometry, not the image size. Logs are read
back with the real libraries (rosbags' AnyReader, mcap + mcap_ros2), never with project code.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from uscenes_tools.sim.manifest import Manifest
from uscenes_tools.sim.params import SynthParams
from uscenes_tools.sim.synth import synthesize
from uscenes_tools.sim.truth import SceneTruth, load_truth

SMALL = dict(scenes_per_session=1, seconds=3.0, width=160, height=96, seed=7)


@dataclass(frozen=True)
class Dataset:
    out: Path
    params: SynthParams
    manifest: Manifest

    @property
    def log(self) -> Path:
        return self.out / self.manifest.scenes[0].file

    @property
    def truth(self) -> SceneTruth:
        return load_truth(self.out / self.manifest.scenes[0].truth)


@dataclass(frozen=True)
class Message:
    topic: str
    msgtype: str
    log_time_ns: int
    msg: Any


def make_dataset(root: Path, **overrides: Any) -> Dataset:
    params = SynthParams(**{**SMALL, **overrides})
    manifest = synthesize(root, params, progress=False)
    return Dataset(root, params, manifest)


@pytest.fixture(scope="session")
def mcap_dataset(tmp_path_factory: pytest.TempPathFactory) -> Dataset:
    """Session 4 (the held-out one, an orbit) as ROS 2 MCAP, with a sonar clock offset."""
    return make_dataset(tmp_path_factory.mktemp("mcap"), sessions=(4,), fmt="mcap",
                        sonar_clock_offset_s=2.5)


@pytest.fixture(scope="session")
def db3_dataset(tmp_path_factory: pytest.TempPathFactory) -> Dataset:
    """Session 6 (a transect) as a ROS 2 rosbag2 sqlite3 directory."""
    return make_dataset(tmp_path_factory.mktemp("db3"), sessions=(6,), fmt="db3")


@pytest.fixture(scope="session")
def bag_dataset(tmp_path_factory: pytest.TempPathFactory) -> Dataset:
    """Session 8 (an approach to a wall or wreck) as a ROS 1 bag."""
    return make_dataset(tmp_path_factory.mktemp("bag"), sessions=(8,), fmt="bag")


def read_rosbags(path: Path) -> list[Message]:
    """All messages of a log, decoded by rosbags' AnyReader."""
    store = get_typestore(Stores.ROS2_HUMBLE)
    with AnyReader([path], default_typestore=store) as reader:
        return [Message(c.topic, c.msgtype, t, reader.deserialize(raw, c.msgtype))
                for c, t, raw in reader.messages()]


def read_mcap(path: Path) -> list[Message]:
    """All messages of an MCAP file, decoded by mcap_ros2 from the embedded schemas."""
    with path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        return [Message(channel.topic, schema.name, message.log_time, decoded)
                for schema, channel, message, decoded in reader.iter_decoded_messages()]
