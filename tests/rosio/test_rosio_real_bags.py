"""Real bags written by other people's tools (tests/data/rosbag2, tests/data/rosbag1; each
folder has its licence and README): every message is decoded, and each topic's count equals
the container's own (metadata.yaml, MCAP statistics, the ROS 1 index), or the bag is refused
in one line where its serialisation is not CDR."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import pytest
from ruamel.yaml import YAML

from uscenes_tools.errors import LogReadError
from uscenes_tools.rosio import open_log
from uscenes_tools.rosio.source import ReaderOptions, shortfalls

DATA = Path(__file__).resolve().parents[1] / "data"
MSGS = DATA / "rosbag2" / "msgs"  # test_msgs' .msg/.srv (ros2/test_interface_files)
ROSBAG2 = sorted(p for p in (DATA / "rosbag2").glob("*/*") if p.is_dir() and p.parent != MSGS)
ROSBAG1 = sorted((DATA / "rosbag1").glob("*.bag"))
NOT_CDR = {"wrong_rmw_test"}


def _read(path: Path, options: ReaderOptions) -> tuple[dict[str, int], dict[str, int], list[str]]:
    with open_log(path, options) as source:
        topics = source.topics()
        for _ in source.messages():
            pass
        short = [s.line() for s in shortfalls(source, topics, topics)]
        return dict(source.read_counts), {n: i.count for n, i in topics.items()}, short


@pytest.mark.parametrize("bag", ROSBAG2 + ROSBAG1, ids=lambda p: f"{p.parent.name}/{p.name}")
def test_every_message_is_decoded_with_the_containers_count(bag: Path) -> None:
    options = ReaderOptions(msg_paths=(MSGS,))
    if bag.name in NOT_CDR:
        with pytest.raises(LogReadError, match=r"serialised as 'wrong_format'; this reader "
                                               r"decodes cdr or ros1 only"):
            _read(bag, options)
        return
    read, expected, short = _read(bag, options)
    assert short == []
    assert {t: n for t, n in read.items() if n} == {t: n for t, n in expected.items() if n}
    metadata = bag / "metadata.yaml"
    if metadata.is_file():  # and both agree with what rosbag2 itself wrote
        info = YAML(typ="safe").load(metadata.read_text())["rosbag2_bagfile_information"]
        assert sum(read.values()) == info["message_count"]


def test_without_msg_paths_custom_types_are_counted_not_decoded() -> None:
    read, expected, short = _read(DATA / "rosbag2" / "sqlite3" / "convert_a", ReaderOptions())
    assert read == {} and expected == {"a_empty": 100, "b_basictypes": 50}
    assert short == [
        "topic a_empty: read 0 of 100 messages (count in metadata.yaml: 100): 100 not decoded "
        "(no definition)",
        "topic b_basictypes: read 0 of 50 messages (count in metadata.yaml: 50): 50 not decoded "
        "(no definition)"]


def test_service_events_decode_from_the_srv_text_the_mcap_carries() -> None:
    bag = DATA / "rosbag2" / "mcap" / "bag_with_topics_and_service_events"
    with open_log(bag) as source:  # no msg_paths: the schema records are enough
        events = [m for m in source.messages() if m.topic.endswith("_service_event")]
    assert len(events) == 8
    assert {len(m.msg.request) + len(m.msg.response) for m in events} == {1}


def test_qos_sentinel_in_the_topics_table_does_not_hide_messages(tmp_path: Path) -> None:
    """The talker bag's topics table writes infinite QoS durations as 2147483647 s while its
    metadata.yaml writes 0 (rosbags' directory reader then matched no connection)."""
    bag = DATA / "rosbag2" / "sqlite3" / "talker"
    qos = sqlite3.connect(bag / "talker.db3").execute(
        "SELECT offered_qos_profiles FROM topics WHERE name = '/topic'").fetchone()[0]
    assert "sec: 2147483647" in qos and "sec: 0" in (bag / "metadata.yaml").read_text()
    read, _, short = _read(bag, ReaderOptions())
    assert read == {"/rosout": 10, "/topic": 10} and short == []


def test_eloquent_db3_without_qos_column_reads(tmp_path: Path) -> None:
    import shutil

    bag = shutil.copytree(DATA / "rosbag2" / "sqlite3" / "cdr_test", tmp_path / "eloquent")
    with sqlite3.connect(bag / "cdr_test_0.db3") as db:
        db.execute("ALTER TABLE topics DROP COLUMN offered_qos_profiles")
        db.execute("ALTER TABLE topics DROP COLUMN type_description_hash")
        db.execute("DROP TABLE IF EXISTS message_definitions")
    read, _, short = _read(bag, ReaderOptions(msg_paths=(MSGS,)))
    assert read == {"/array_topic": 4, "/test_topic": 3} and short == []


@pytest.mark.parametrize("version", [1, 2, 3, 9])
def test_metadata_versions_rosbag2_documents(tmp_path: Path, version: int) -> None:
    """Versions 1-3 lack QoS (1-2 also compression keys), version 9 writes QoS as a list."""
    import shutil

    bag = shutil.copytree(DATA / "rosbag2" / "sqlite3" / "talker", tmp_path / f"v{version}")
    yaml = YAML(typ="safe")
    data = yaml.load((bag / "metadata.yaml").read_text())
    info = data["rosbag2_bagfile_information"]
    info["version"] = version
    for entry in info["topics_with_message_count"]:
        if version < 4:
            entry["topic_metadata"].pop("offered_qos_profiles")
        else:
            entry["topic_metadata"]["offered_qos_profiles"] = [{"history": 3, "depth": 0}]
    if version < 3:
        info.pop("compression_format")
        info.pop("compression_mode")
    if version < 4:
        info["relative_file_paths"] = [f"v{version}/talker.db3"]  # relative to the parent then
    with (bag / "metadata.yaml").open("w") as stream:
        yaml.dump(data, stream)
    read, _, short = _read(bag, ReaderOptions())
    assert read == {"/rosout": 10, "/topic": 10} and short == []


def test_qa_lists_the_topics_that_read_short() -> None:
    from uscenes_tools.qa.inputs import read_topic_samples

    samples, problems = read_topic_samples(DATA / "rosbag2" / "sqlite3" / "convert_a")
    assert samples["a_empty"].stamps_ns.size == 0
    assert ("topic a_empty: read 0 of 100 messages (count in metadata.yaml: 100): 100 not "
            "decoded (no definition)") in problems


def test_inspect_times_topics_it_cannot_decode() -> None:
    from uscenes_tools.rosio.inspect import inspect_log

    summary = inspect_log(DATA / "rosbag2" / "sqlite3" / "convert_a")
    (empty,) = [t for t in summary.topics if t.name == "a_empty"]
    assert (empty.count, empty.container_count) == (0, 100)
    assert empty.rate_hz is not None and empty.first_log_time_ns is not None


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_message_compression_reads_the_same_messages(tmp_path: Path, storage: str) -> None:
    """rosbag2's ``message`` compression mode (each message a zstd frame), made from the real
    talker bag: the same messages decode as from the uncompressed one."""
    import shutil

    import zstandard
    from mcap.reader import SeekingReader
    from mcap.writer import Writer as McapWriter

    bag = shutil.copytree(DATA / "rosbag2" / storage / "talker", tmp_path / "talker")
    compress = zstandard.ZstdCompressor().compress
    if storage == "sqlite3":
        with sqlite3.connect(bag / "talker.db3") as db:
            rows = db.execute("SELECT id, data FROM messages").fetchall()
            db.executemany("UPDATE messages SET data = ? WHERE id = ?",
                           [(compress(data), key) for key, data in rows])
    else:
        source_bytes = (bag / "talker.mcap").read_bytes()
        (bag / "plain.mcap").write_bytes(source_bytes)
        with (bag / "plain.mcap").open("rb") as source, (bag / "talker.mcap").open("wb") as target:
            writer, ids = McapWriter(target), {}
            writer.start(profile="ros2", library="test")
            for schema, channel, message in SeekingReader(source).iter_messages():
                if ("s", schema.id) not in ids:
                    ids["s", schema.id] = writer.register_schema(schema.name, schema.encoding,
                                                                 schema.data)
                if ("c", channel.id) not in ids:
                    ids["c", channel.id] = writer.register_channel(
                        channel.topic, channel.message_encoding, ids["s", schema.id])
                writer.add_message(ids["c", channel.id], message.log_time,
                                   compress(message.data), message.publish_time)
            writer.finish()
        (bag / "plain.mcap").unlink()
    yaml = YAML(typ="safe")
    data = yaml.load((bag / "metadata.yaml").read_text())
    data["rosbag2_bagfile_information"].update(compression_format="zstd", compression_mode="message")
    with (bag / "metadata.yaml").open("w") as stream:
        yaml.dump(data, stream)

    def texts(path: Path) -> list[str]:
        with open_log(path) as source:
            return [m.msg.data for m in source.messages(["/topic"])]

    assert texts(bag) == texts(DATA / "rosbag2" / storage / "talker") and len(texts(bag)) == 10


def test_ros1_constants_are_left_out_of_the_wire_definition() -> None:
    from uscenes_tools.rosio.definitions import without_ros1_constants

    text = ("uint8 DEBUG=1  # a constant\nuint8 a = 1\nstring s=with # and = inside\n"
            "Header header  # a field, x = 1 in its comment\n" + "=" * 80 + "\nMSG: std_msgs/Header\n"
            "uint32 seq\n")
    assert without_ros1_constants(text) == (
        "Header header  # a field, x = 1 in its comment\n" + "=" * 80 + "\nMSG: std_msgs/Header\n"
        "uint32 seq\n")
