"""A recording read back: its files in order, its configuration, its messages as plain data.

A recording is one ``.mcap`` file or a directory of them (one session's numbered files, in name
order; another session's files in the same directory are left out). A file the daemon did not
finish (killed) has no summary section and is read front to back; one cut inside a record ends
where its last complete chunk does (:attr:`RecordingReader.truncated` says where). A file that is
no MCAP, or has no configuration, is a :class:`RecordingError` naming it.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import yaml

from companion.config import Config, from_dict
from companion.errors import CompanionError, ConfigError
from companion.record.recorder import FILE_PREFIX
from companion.record.schemas import METADATA_NAME

log = logging.getLogger(__name__)

MCAP_MAGIC = b"\x89MCAP0\r\n"


class RecordingError(CompanionError):
    """A recording that cannot be read (not MCAP, no configuration, nothing in it)."""


@dataclass(frozen=True)
class RecordedMessage:
    topic: str
    log_time_s: float  # the daemon's clock when the event was recorded [s]
    data: dict[str, Any]


def recording_files(path: str | Path) -> list[Path]:
    """The files of a recording: ``path`` itself, or the newest session's numbered files in a directory."""
    p = Path(path)
    if p.is_dir():
        files = sorted(p.glob(f"{FILE_PREFIX}*.mcap"))
        if not files:
            raise RecordingError(f"{p}: no {FILE_PREFIX}*.mcap recording in this directory")
        session = files[-1].name.rsplit("-", 1)[0]
        return [f for f in files if f.name.rsplit("-", 1)[0] == session]
    if not p.is_file():
        raise RecordingError(f"{p}: no such recording")
    return [p]


class RecordingReader:
    """Reads a recording's files in order; ``overrides`` (dotted key -> value, e.g.
    ``{"safety.min_hold_s": 1.0}``) change the recorded configuration (ConfigError on a bad key)."""

    def __init__(self, path: str | Path, overrides: dict[str, Any] | None = None) -> None:
        self.files = recording_files(path)
        self.truncated: str | None = None  # where a file ended inside a record
        meta = self._metadata(self.files[0])
        try:
            data = yaml.safe_load(meta["config_yaml"])
            for key, value in (overrides or {}).items():
                node = data
                *parents, leaf = key.split(".")
                for k in parents:
                    if not isinstance(node.get(k), dict):
                        raise ConfigError(f"--set {key}: no section {k!r} in the configuration")
                    node = node[k]
                if leaf not in node:
                    raise ConfigError(f"--set {key}: no key {leaf!r} in {'.'.join(parents) or 'the configuration'}")
                node[leaf] = value
            self.config: Config = from_dict(Config, data, path=f"{self.files[0]} config")
            self.clock_offset_s = float(meta["clock_offset_s"])
        except ConfigError:
            raise
        except (KeyError, ValueError, yaml.YAMLError, CompanionError) as e:
            raise RecordingError(f"{self.files[0]}: its configuration metadata is unreadable: {e}") from e

    @staticmethod
    def _records(f: Any) -> Iterator[Any]:
        """The file's records front to back (chunks opened), whether or not it was finished."""
        from mcap.stream_reader import StreamReader

        return iter(StreamReader(f, skip_magic=False).records)

    @classmethod
    def _metadata(cls, path: Path) -> dict[str, str]:
        from mcap.records import Metadata

        with open(path, "rb") as f:
            head = f.read(len(MCAP_MAGIC))
            if head != MCAP_MAGIC:
                raise RecordingError(f"{path}: not an MCAP file (it starts with {head[:8]!r}, not the MCAP magic)")
            f.seek(0)
            try:
                for r in cls._records(f):
                    if isinstance(r, Metadata) and r.name == METADATA_NAME:
                        return dict(r.metadata)
            except Exception as e:  # noqa: BLE001 - the mcap package raises several kinds on a damaged file
                raise RecordingError(f"{path}: damaged before its configuration metadata ({type(e).__name__}: {e})") from e
        raise RecordingError(f"{path}: no '{METADATA_NAME}' metadata: not a companion recording (or cut before it)")

    def messages(self, topics: tuple[str, ...] | None = None) -> Iterator[RecordedMessage]:
        """Every message of the recording (``topics``: of these channels) in the order recorded."""
        from mcap.records import Channel, Message

        for path in self.files:
            channels: dict[int, str] = {}
            last = None
            with open(path, "rb") as f:
                it = self._records(f)
                while True:
                    try:
                        r = next(it)
                    except StopIteration:
                        break
                    except Exception as e:  # noqa: BLE001 - a file cut inside a record (a killed daemon)
                        when = f"after {last:.3f} s" if last is not None else "before its first message"
                        self.truncated = f"{path.name}: ends inside a record {when} ({type(e).__name__}: {e})"
                        log.warning("recording %s", self.truncated)
                        break
                    if isinstance(r, Channel):
                        channels[r.id] = r.topic
                        continue
                    if not isinstance(r, Message):
                        continue
                    topic = channels.get(r.channel_id)
                    if topic is None:
                        raise RecordingError(f"{path}: a message on channel {r.channel_id}, which the file never declared")
                    t = r.log_time * 1e-9 - self.clock_offset_s
                    last = t
                    if topics is not None and topic not in topics:
                        continue
                    try:
                        data = json.loads(r.data)
                    except ValueError as e:
                        raise RecordingError(f"{path}: message on {topic} at {t:.3f} s is not JSON: {e}") from e
                    yield RecordedMessage(topic, t, data)
