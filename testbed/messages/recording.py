"""MCAP recordings of ROS 2 topics: what ``ldt run --mcap`` and ``ldt twin record --mcap`` write.

An MCAP file (the ``mcap`` package's writer, ``ros2`` profile) holds each topic as a channel
with its ROS 2 schema (``ros2msg``: the message definition with its dependencies, as rosbags
generates it from the same type store that serialises the messages) and each message as the CDR
bytes a ROS 2 node would have received, so Foxglove, ``ros2 bag``, rosbags' reader (it opens a
``.mcap`` file as a bag) and mcap-ros2-support's decoder read it without the testbed.

Times: a message's ``log_time`` and ``publish_time`` are the run clock's seconds as ns plus the
recording's ``epoch_ns`` (a wall-clock origin: the tap's start for ``ldt run``), so a viewer's
timeline shows the run in its own pace; the header stamps inside the messages stay on the run clock
(``testbed.messages.ego``).

The file is written to ``PATH.part`` and renamed when closed, so a file at ``PATH`` is complete.
"""

from __future__ import annotations

import os
from collections import Counter
from pathlib import Path
from typing import Any

from testbed.messages import ego


class McapRecorder:
    """One MCAP file being written; ``write(topic, ros_type, t, cdr)`` per message, ``close()`` at the end."""

    def __init__(self, path: str | os.PathLike[str], *, epoch_ns: int = 0, metadata: dict[str, str] | None = None,
                 compression: str = "zstd") -> None:
        from mcap.writer import CompressionType, Writer

        self.path = Path(path)
        self.epoch_ns = int(epoch_ns)
        self._part = self.path.with_name(self.path.name + ".part")
        self._fh = open(self._part, "wb")  # noqa: SIM115 - held until close()
        try:
            self._writer = Writer(self._fh, compression=CompressionType[compression.upper()])
            self._writer.start(profile="ros2", library="ldt-testbed")
            if metadata:
                self._writer.add_metadata("ldt", {str(k): str(v) for k, v in metadata.items()})
        except BaseException:
            self._fh.close()
            self._part.unlink(missing_ok=True)
            raise
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: Counter[str] = Counter()
        self.counts: Counter[str] = Counter()
        """Messages written per topic."""
        self.closed = False

    def _channel(self, topic: str, ros_type: str) -> int:
        ch = self._channels.get(topic)
        if ch is None:
            sid = self._schemas.get(ros_type)
            if sid is None:
                sid = self._writer.register_schema(name=ros_type, encoding="ros2msg",
                                                   data=ego.msgdef(ros_type).encode())
                self._schemas[ros_type] = sid
            ch = self._writer.register_channel(topic=topic, message_encoding="cdr", schema_id=sid)
            self._channels[topic] = ch
        return ch

    def write(self, topic: str, ros_type: str, t: float, cdr: bytes | bytearray | memoryview,
              publish_ns: int | None = None) -> None:
        """One message of ``topic`` (``ros_type``, CDR bytes with their encapsulation header) at run time ``t``."""
        if self.closed:
            raise ValueError(f"MCAP file {self.path} is closed")
        ch = self._channel(topic, ros_type)
        log_ns = self.epoch_ns + max(0, int(round(float(t) * 1e9)))
        self._seq[topic] += 1
        self._writer.add_message(channel_id=ch, log_time=log_ns, data=bytes(cdr),
                                 publish_time=log_ns if publish_ns is None else int(publish_ns),
                                 sequence=self._seq[topic])
        self.counts[topic] += 1

    def close(self) -> None:
        """Finish the file (summary, index) and move it to its path."""
        if self.closed:
            return
        self.closed = True
        try:
            self._writer.finish()
        finally:
            self._fh.close()
        os.replace(self._part, self.path)

    def __enter__(self) -> McapRecorder:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def check_output(path: str | os.PathLike[str]) -> Path:
    """``path`` as an MCAP output: its folder must exist and the file must not (errors name it).

    Checked before a run starts, so a typo does not cost the run."""
    from testbed.errors import UserError

    p = Path(path).expanduser().resolve()
    if p.suffix != ".mcap":
        raise UserError(f"--mcap {path}: the file name must end in .mcap (rosbags and Foxglove go by it)")
    if not p.parent.is_dir():
        raise UserError(f"--mcap {path}: folder {p.parent} does not exist")
    if p.exists():
        raise UserError(f"--mcap {path}: the file exists; give a new name")
    return p


def read_counts(path: str | os.PathLike[str]) -> dict[str, int]:
    """Messages per topic of an MCAP file, from its summary (mcap's reader)."""
    from mcap.reader import make_reader

    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    if summary is None or summary.statistics is None:
        return {}
    topics = {cid: ch.topic for cid, ch in summary.channels.items()}
    return {topics[cid]: n for cid, n in summary.statistics.channel_message_counts.items()}
