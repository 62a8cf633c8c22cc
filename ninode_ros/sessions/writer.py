"""Writing a session file: one rosbag2-compatible MCAP file (docs/sessions.md), no ROS needed.

The recorder node feeds it the raw CDR bytes it receives; tests and benchmarks write sessions with it directly.
Guarantees: the file is created exclusively (never overwritten); flush() ends the chunk in progress and fsyncs, so
everything written before a flush survives kill -9; close() writes the rosbag2 metadata record, summary and footer.
"""
from __future__ import annotations

import os
import time
from pathlib import Path

from ninode_ros.sessions import schema as ms
from ninode_ros.sessions.mcap_file import McapWriter

CHUNK_SIZE = 1024 * 1024
LIBRARY = 'ninode_ros recorder'


class SessionWriteError(ValueError):
    """The session file cannot be created; the message names the path and why."""


class SessionWriter:
    """One rosbag2-compatible MCAP file (no ROS needed): schemas, channels, messages, timed chunk flushes, close.

    The file is created exclusively (an existing file is never overwritten). close() is idempotent and writes the
    rosbag2 metadata record, the summary and the footer.
    """

    def __init__(self, path, custom_data: dict[str, str], chunk_size: int = CHUNK_SIZE):
        self.path = Path(path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as e:      # a file where a folder must be, a folder that cannot be made
            raise SessionWriteError(f'output {self.path}: cannot make its folder {self.path.parent} '
                                    f'({e.strerror})') from None
        try:
            self._file = open(self.path, 'xb')
        except FileExistsError:
            raise SessionWriteError(f'output {self.path} exists; the recorder never overwrites a session') from None
        except OSError as e:
            raise SessionWriteError(f'output {self.path}: cannot create ({e.strerror})') from None
        self.custom_data = dict(custom_data)
        self._writer = McapWriter(self._file, profile=ms.PROFILE, library=LIBRARY, chunk_size=chunk_size)
        self._writer.add_metadata(ms.SESSION_METADATA_RECORD, self.custom_data)
        self._schemas: dict[str, int] = {}
        self.topics: dict[int, ms.TopicRecord] = {}
        self._offered: dict[int, list[dict]] = {}
        self.closed = False
        self.flush()

    def add_topic(self, name: str, type_name: str, offered_qos: list[dict]) -> int:
        """Register the channel of a topic (and its type's schema once); returns the channel id."""
        if type_name not in self._schemas:
            self._schemas[type_name] = self._writer.add_schema(
                name=type_name, encoding=ms.SCHEMA_ENCODING, data=ms.message_definition(type_name).encode())
        type_hash = ms.type_hash(type_name)
        channel_id = self._writer.add_channel(
            topic=name, message_encoding=ms.MESSAGE_ENCODING, schema_id=self._schemas[type_name],
            metadata={'offered_qos_profiles': ms.qos_dicts_yaml(offered_qos),
                      'topic_type_hash': type_hash})
        self.topics[channel_id] = ms.TopicRecord(name=name, type=type_name, type_description_hash=type_hash)
        self._offered[channel_id] = []
        self.note_offered_qos(channel_id, offered_qos)
        return channel_id

    def note_offered_qos(self, channel_id: int, offered_qos: list[dict]) -> None:
        """Remember publishers' QoS seen after the channel was written (they go into the rosbag2 record)."""
        for profile in offered_qos:
            if profile not in self._offered[channel_id]:
                self._offered[channel_id].append(profile)

    def write(self, channel_id: int, log_time: int, publish_time: int, data: bytes) -> None:
        """One message of the channel (sequence = its index on the channel: 0, 1, 2, ...)."""
        if channel_id not in self.topics:
            raise KeyError(channel_id)
        self._writer.add_message(channel_id, self._writer.message_counts.get(channel_id, 0), log_time, publish_time,
                                 data)

    def message_count(self, channel_id: int) -> int:
        if channel_id not in self.topics:
            raise KeyError(channel_id)
        return self._writer.message_counts.get(channel_id, 0)

    def flush(self) -> None:
        """Close the chunk in progress (if it holds messages), write it, flush and fsync the file."""
        self._writer.flush()
        os.fsync(self._file.fileno())

    def bag_metadata(self, end_ns: int) -> dict:
        written = self._writer.message_count > 0
        start = self._writer.message_start_time if written else int(self.custom_data[ms.KEY_START_NS])
        duration = (self._writer.message_end_time - start) if written else 0
        custom = dict(self.custom_data, **{ms.KEY_END_NS: str(int(end_ns))})
        topics = [ms.TopicRecord(name=t.name, type=t.type, offered_qos_profiles=tuple(self._offered[cid]),
                                 type_description_hash=t.type_description_hash, message_count=self.message_count(cid))
                  for cid, t in self.topics.items()]
        return ms.bag_metadata(file_name=self.path.name, starting_time_ns=start, duration_ns=duration, topics=topics,
                               custom_data=custom, ros_distro=os.environ.get('ROS_DISTRO', 'jazzy'))

    def add_closing_custom_data(self, entries: dict[str, str]) -> None:
        """Entries (str -> str) for the custom_data of the rosbag2 record written on close (not in the record written
        at start)."""
        self.custom_data.update(entries)

    def close(self, end_ns: int | None = None) -> None:
        if self.closed:
            return
        self.closed = True
        end_ns = time.time_ns() if end_ns is None else end_ns
        self._writer.add_metadata(ms.ROSBAG2_METADATA_RECORD,
                                  {'serialized_metadata': ms.bag_metadata_yaml(self.bag_metadata(end_ns))})
        self._writer.finish()
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()
