"""ROS 1 and ROS 2 bags through `rosbags` (no ROS install): a `Bag` opens a `.bag` file or a ROS 2
bag folder, checks that the topics asked for exist with a usable type (else lists every topic with
its type), and streams their messages in recording order without holding them."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.typesys import Stores, get_typestore

from reloc.ingest.errors import IngestError


class Bag:
    """An open bag (use as a context manager). `path`: a ROS 1 `.bag` file or a ROS 2 bag folder
    (holding metadata.yaml). Message types are named the ROS 2 way (`sensor_msgs/msg/Image`) for
    both."""

    def __init__(self, path: Path):
        self.path = Path(path)
        if not self.path.exists():
            raise IngestError(f"{self.path}: no such bag (a ROS 1 .bag file or a ROS 2 bag folder)")
        ros1 = self.path.suffix == ".bag"
        # Bags written without type definitions (some ROS 2 recorders) fall back on these.
        store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
        try:
            self.reader = AnyReader([self.path], default_typestore=store)
            self.reader.open()
        except (AnyReaderError, OSError, ValueError) as err:
            raise IngestError(f"{self.path}: cannot be read as a ROS {'1' if ros1 else '2'} bag ({err})") from None
        self.types = {c.topic: c.msgtype for c in self.reader.connections}

    def __enter__(self) -> Bag:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self.reader.stack is not None:
            self.reader.close()

    @property
    def start_ns(self) -> int:
        return int(self.reader.start_time)

    @property
    def end_ns(self) -> int:
        return int(self.reader.end_time)

    def topics_text(self) -> str:
        """Every topic with its type and message count, one per line."""
        counts: dict[str, int] = {}
        for c in self.reader.connections:
            counts[c.topic] = counts.get(c.topic, 0) + c.msgcount
        return "\n".join(f"  {t}  [{self.types[t]}, {counts[t]} messages]" for t in sorted(self.types))

    def require(self, topic: str, types: tuple[str, ...], option: str) -> str:
        """The type of `topic`, which must be one of `types`; raises listing the bag's topics
        (`option`: the flag that names the topic, for the message)."""
        if topic not in self.types:
            raise IngestError(f"{self.path} has no topic {topic!r} ({option}); its topics are:\n{self.topics_text()}")
        if self.types[topic] not in types:
            raise IngestError(
                f"{self.path}: topic {topic!r} is {self.types[topic]}, not one of {', '.join(types)} ({option}); "
                f"its topics are:\n{self.topics_text()}"
            )
        return self.types[topic]

    def messages(self, topics: list[str], start_ns: int | None = None) -> Iterator[tuple[str, str, int, bytes]]:
        """`(topic, type, bag time ns, raw bytes)` of the topics' messages in recording order, from
        bag time `start_ns` on."""
        conns = [c for c in self.reader.connections if c.topic in topics]
        for conn, t, raw in self.reader.messages(connections=conns, start=start_ns):
            yield conn.topic, conn.msgtype, int(t), raw

    def deserialize(self, raw: bytes, msgtype: str):
        """The message object; rosbags' errors become ValueError (a corrupt message)."""
        try:
            return self.reader.deserialize(raw, msgtype)
        except (AnyReaderError, IndexError, ValueError, UnicodeDecodeError) as err:
            raise ValueError(f"does not deserialise as {msgtype} ({type(err).__name__}: {err})") from None
