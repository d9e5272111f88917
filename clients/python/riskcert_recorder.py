"""Record Gymnasium rollouts as MCAP for riskcert, and submit them to a riskcert server.

The file follows riskcert's MCAP convention (``proto/rollout.proto``):

* one message per environment step on ``/rollout/step`` with the fields ``episode``, ``t``,
  ``observation`` (s_t, the observation the policy acted on), ``action`` (a_t), ``reward``
  (r_t), ``terminated`` and ``truncated`` (what ``env.step`` returned for a_t);
* one summary per episode on ``/rollout/episode`` (``episode``, ``steps``, ``terminated``,
  ``truncated``, ``seed``), which riskcert cross-checks against the steps;
* the run metadata in a Metadata record named ``rollout`` (each value a string; riskcert
  parses values that are JSON, so numbers and lists are written as JSON text);
* messages encoded ``json`` (schema encoding ``jsonschema``) or ``protobuf`` (schema
  ``riskcert.rollout.v1.Step`` with the FileDescriptorSet of ``proto/rollout.proto``,
  encoded here by hand: no ``protoc`` or ``protobuf`` package is needed), in zstd chunks.

Example::

    import gymnasium as gym
    from riskcert_recorder import RecordRollouts, submit

    env = RecordRollouts(gym.make("Pendulum-v1"), "rollouts.mcap",
                         policy_id="ppo-42", discount=0.99, return_range=(-1700, 0))
    for episode in range(10):
        obs, info = env.reset(seed=episode)
        done = False
        while not done:
            obs, reward, terminated, truncated, info = env.step(policy(obs))
            done = terminated or truncated
    env.close()                       # finishes the MCAP file
    status, location, body = submit("rollouts.mcap", "http://riskcert:8080", preset="paper")

Requires the ``mcap`` package (``pip install mcap``, which brings ``zstandard`` and ``lz4``);
the wrapper needs ``gymnasium`` and ``numpy``.
"""

from __future__ import annotations

import json
import math
import struct
import urllib.parse
import urllib.request
from typing import IO, Any, Dict, Iterable, Mapping, Optional, Sequence, Tuple, Union

from mcap.writer import CompressionType, Writer

__all__ = [
    "STEP_TOPIC",
    "EPISODE_TOPIC",
    "METADATA_NAME",
    "RolloutWriter",
    "RecordRollouts",
    "submit",
    "encode_step_protobuf",
    "encode_episode_protobuf",
]

STEP_TOPIC = "/rollout/step"
EPISODE_TOPIC = "/rollout/episode"
METADATA_NAME = "rollout"
STEP_SCHEMA_NAME = "riskcert.rollout.v1.Step"
EPISODE_SCHEMA_NAME = "riskcert.rollout.v1.Episode"

# FileDescriptorSet of proto/rollout.proto, as riskcert builds it
# (riskcert::ingest::mcap::proto::file_descriptor_set_bytes); a Rust test keeps it current.
FILE_DESCRIPTOR_SET_HEX = (
    "0acc040a217269736b636572742f726f6c6c6f75742f76312f726f6c6c6f75742e70726f746f1213"
    "7269736b636572742e726f6c6c6f75742e763122be010a045374657012180a07657069736f646518"
    "01200128045207657069736f6465120c0a017418022001280452017412200a0b6f62736572766174"
    "696f6e180320032802520b6f62736572766174696f6e12160a06616374696f6e1804200328025206"
    "616374696f6e12160a067265776172641805200128015206726577617264121e0a0a7465726d696e"
    "61746564180620012808520a7465726d696e61746564121c0a097472756e63617465641807200128"
    "0852097472756e63617465642299010a07457069736f646512180a07657069736f64651801200128"
    "045207657069736f646512140a05737465707318022001280452057374657073121e0a0a7465726d"
    "696e61746564180320012808520a7465726d696e61746564121c0a097472756e6361746564180420"
    "01280852097472756e636174656412170a0473656564180520012803480052047365656488010142"
    "070a055f7365656422ac010a0b52756e4d6574616461746112150a06656e765f6964180120012809"
    "5205656e764964121b0a09706f6c6963795f69641802200128095208706f6c6963794964121a0a08"
    "646973636f756e741803200128015208646973636f756e7412210a0c72657475726e5f72616e6765"
    "180420032801520b72657475726e52616e6765122a0a116d61785f657069736f64655f7374657073"
    "180520012804520f6d6178457069736f64655374657073620670726f746f33"
)

STEP_JSON_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "riskcert.rollout.v1.Step",
    "type": "object",
    "required": ["episode", "t", "observation", "action", "reward", "terminated", "truncated"],
    "properties": {
        "episode": {"type": "integer", "minimum": 0},
        "t": {"type": "integer", "minimum": 0},
        "observation": {"type": "array", "items": {"type": "number"}, "minItems": 1},
        "action": {"type": "array", "items": {"type": "number"}},
        "reward": {"type": "number"},
        "terminated": {"type": "boolean"},
        "truncated": {"type": "boolean"},
    },
}

EPISODE_JSON_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "riskcert.rollout.v1.Episode",
    "type": "object",
    "required": ["episode", "steps", "terminated", "truncated"],
    "properties": {
        "episode": {"type": "integer", "minimum": 0},
        "steps": {"type": "integer", "minimum": 1},
        "terminated": {"type": "boolean"},
        "truncated": {"type": "boolean"},
        "seed": {"type": ["integer", "null"]},
    },
}


# --- protobuf, by hand ------------------------------------------------------------------


def _varint(n: int) -> bytes:
    if not -(1 << 63) <= n < (1 << 64):
        raise ValueError("%d does not fit a protobuf varint (int64 or uint64)" % n)
    n &= (1 << 64) - 1  # int64 negatives as two's complement, like protobuf
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        if n:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def _packed_floats(field: int, values: Sequence[float]) -> bytes:
    if not values:
        return b""
    payload = struct.pack("<%df" % len(values), *values)
    return _varint(field << 3 | 2) + _varint(len(payload)) + payload


def encode_step_protobuf(
    episode: int,
    t: int,
    observation: Sequence[float],
    action: Sequence[float],
    reward: float,
    terminated: bool,
    truncated: bool,
) -> bytes:
    """Encodes a ``riskcert.rollout.v1.Step`` (proto3, default values omitted)."""
    out = bytearray()
    if episode:
        out += b"\x08" + _varint(episode)
    if t:
        out += b"\x10" + _varint(t)
    out += _packed_floats(3, observation)
    out += _packed_floats(4, action)
    if reward != 0.0 or math.copysign(1.0, reward) < 0:
        out += b"\x29" + struct.pack("<d", reward)
    if terminated:
        out += b"\x30\x01"
    if truncated:
        out += b"\x38\x01"
    return bytes(out)


def encode_episode_protobuf(
    episode: int, steps: int, terminated: bool, truncated: bool, seed: Optional[int]
) -> bytes:
    """Encodes a ``riskcert.rollout.v1.Episode``."""
    out = bytearray()
    if episode:
        out += b"\x08" + _varint(episode)
    if steps:
        out += b"\x10" + _varint(steps)
    if terminated:
        out += b"\x18\x01"
    if truncated:
        out += b"\x20\x01"
    if seed is not None:
        out += b"\x28" + _varint(seed)
    return bytes(out)


# --- the writer -------------------------------------------------------------------------


def _metadata_strings(metadata: Mapping[str, Any]) -> Dict[str, str]:
    """Metadata values as MCAP strings, as riskcert reads them back: a string stays as it is
    unless it would parse as JSON (``"42"``, ``"null"``, ``"[1, 2]"``), which riskcert would
    read as that value, so it is JSON-quoted; anything else is JSON (numpy scalars and arrays
    as their Python values). A value JSON cannot hold (NaN, a set, an object) is a
    ``ValueError`` naming the key."""
    out = {}
    for k, v in metadata.items():
        if v is None:
            continue
        if isinstance(v, str):
            try:
                json.loads(v)
            except ValueError:
                out[str(k)] = v
            else:
                out[str(k)] = json.dumps(v)
            continue
        if isinstance(v, tuple):
            v = list(v)
        if hasattr(v, "tolist"):  # numpy scalars and arrays
            v = v.tolist()
        try:
            out[str(k)] = json.dumps(v, allow_nan=False)
        except (TypeError, ValueError) as e:
            raise ValueError("metadata %r: %r cannot be written as JSON (%s)" % (k, v, e)) from None
    return out


def _whole(name: str, v: Any, lo: int, hi: int) -> int:
    """``v`` as an int in [lo, hi], or a ``ValueError`` naming ``name``."""
    if isinstance(v, bool) or not isinstance(v, int):
        if hasattr(v, "item") and isinstance(v.item(), int):  # numpy integers
            v = v.item()
        else:
            raise ValueError("%s must be a whole number, not %r" % (name, v))
    if not lo <= v <= hi:
        raise ValueError("%s %d is outside [%d, %d]" % (name, v, lo, hi))
    return v


_U64 = (0, (1 << 64) - 1)
_I64 = (-(1 << 63), (1 << 63) - 1)


def _floats(x: Any) -> list:
    """A flat list of Python floats (f32 values, exactly) from a scalar, list or array."""
    try:
        import numpy as np

        return [float(v) for v in np.asarray(x, dtype=np.float32).ravel()]
    except ImportError:  # pragma: no cover - numpy comes with gymnasium
        if isinstance(x, (int, float)):
            return [float(struct.unpack("<f", struct.pack("<f", x))[0])]
        return [float(struct.unpack("<f", struct.pack("<f", v))[0]) for v in x]


class RolloutWriter:
    """Writes rollout steps to an MCAP file following riskcert's convention.

    ``output`` is a path or a binary stream; ``encoding`` is ``"json"`` or ``"protobuf"``;
    ``compression`` is ``"zstd"`` (default), ``"lz4"`` or ``"none"``. ``metadata`` becomes
    the ``rollout`` Metadata record (written when the file is finished, so
    :meth:`set_metadata` may add to it until then).
    """

    def __init__(
        self,
        output: Union[str, IO[bytes]],
        encoding: str = "json",
        compression: str = "zstd",
        metadata: Optional[Mapping[str, Any]] = None,
        chunk_size: int = 1 << 20,
    ):
        if encoding not in ("json", "protobuf"):
            raise ValueError("encoding must be 'json' or 'protobuf'")
        comp = {
            "zstd": CompressionType.ZSTD,
            "lz4": CompressionType.LZ4,
            "none": CompressionType.NONE,
        }[compression]
        _metadata_strings(metadata or {})  # refused now, not when the file is finished
        self._own = isinstance(output, str)
        self._stream = open(output, "wb") if self._own else output
        self._writer = Writer(self._stream, chunk_size=chunk_size, compression=comp)
        self._writer.start(profile="", library="riskcert-recorder")
        self.encoding = encoding
        self._metadata: Dict[str, Any] = dict(metadata or {})
        if encoding == "protobuf":
            fds = bytes.fromhex(FILE_DESCRIPTOR_SET_HEX)
            step_schema = self._writer.register_schema(STEP_SCHEMA_NAME, "protobuf", fds)
            ep_schema = self._writer.register_schema(EPISODE_SCHEMA_NAME, "protobuf", fds)
        else:
            step_schema = self._writer.register_schema(
                STEP_SCHEMA_NAME, "jsonschema", json.dumps(STEP_JSON_SCHEMA).encode()
            )
            ep_schema = self._writer.register_schema(
                EPISODE_SCHEMA_NAME, "jsonschema", json.dumps(EPISODE_JSON_SCHEMA).encode()
            )
        self._step_channel = self._writer.register_channel(STEP_TOPIC, encoding, step_schema)
        self._episode_channel = self._writer.register_channel(EPISODE_TOPIC, encoding, ep_schema)
        self._sequence = 0
        self._clock = 0
        self._finished = False

    def set_metadata(self, **values: Any) -> None:
        """Adds or replaces run metadata (env_id, policy_id, discount, return_range, …); a
        value JSON cannot hold is a ``ValueError`` here, and nothing is changed."""
        _metadata_strings(values)
        self._metadata.update(values)

    def _put(self, channel: int, data: bytes) -> None:
        self._sequence += 1
        self._clock += 1
        self._writer.add_message(
            channel, log_time=self._clock, data=data, publish_time=self._clock, sequence=self._sequence
        )

    def write_step(
        self,
        episode: int,
        t: int,
        observation: Any,
        action: Any,
        reward: float,
        terminated: bool,
        truncated: bool,
    ) -> None:
        """Writes one step message (observation and action are flattened to float32)."""
        episode, t = _whole("episode", episode, *_U64), _whole("t", t, *_U64)
        obs, act, reward = _floats(observation), _floats(action), float(reward)
        if self.encoding == "protobuf":
            data = encode_step_protobuf(episode, t, obs, act, reward, bool(terminated), bool(truncated))
        else:
            data = json.dumps(
                {
                    "episode": episode,
                    "t": t,
                    "observation": obs,
                    "action": act,
                    "reward": reward,
                    "terminated": bool(terminated),
                    "truncated": bool(truncated),
                },
                allow_nan=False,
                separators=(",", ":"),
            ).encode()
        self._put(self._step_channel, data)

    def write_episode(
        self, episode: int, steps: int, terminated: bool, truncated: bool, seed: Optional[int] = None
    ) -> None:
        """Writes the ``/rollout/episode`` summary of a finished episode."""
        episode, steps = _whole("episode", episode, *_U64), _whole("steps", steps, *_U64)
        if seed is not None:
            seed = _whole("seed", seed, *_I64)
        if self.encoding == "protobuf":
            data = encode_episode_protobuf(episode, steps, bool(terminated), bool(truncated), seed)
        else:
            data = json.dumps(
                {
                    "episode": episode,
                    "steps": steps,
                    "terminated": bool(terminated),
                    "truncated": bool(truncated),
                    "seed": seed,
                },
                separators=(",", ":"),
            ).encode()
        self._put(self._episode_channel, data)

    def finish(self) -> None:
        """Writes the metadata record and the summary; closes a file opened by path."""
        if self._finished:
            return
        strings = _metadata_strings(self._metadata)
        self._finished = True
        if strings:
            self._writer.add_metadata(METADATA_NAME, strings)
        self._writer.finish()
        if self._own:
            self._stream.close()

    def __enter__(self) -> "RolloutWriter":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.finish()


try:
    import gymnasium as _gym

    _WrapperBase = _gym.Wrapper
except ImportError:  # pragma: no cover - the writer works without gymnasium
    _gym = None
    _WrapperBase = object


class RecordRollouts(_WrapperBase):  # type: ignore[misc, valid-type]
    """A Gymnasium wrapper that records every ``env.step`` into an MCAP file.

    Each ``reset`` starts an episode (ids 0, 1, 2, …); each ``step(action)`` writes the
    observation the action was taken in, the action, the reward and the end flags. An
    episode ends when a step returns ``terminated`` or ``truncated`` (or when ``reset`` or
    ``close`` comes first; then both flags are false). A step that returns both, as
    Gymnasium allows on a time limit's last step, is recorded as terminated only. ``close`` finishes the file.

    ``env_id`` and ``max_episode_steps`` are taken from ``env.spec`` unless given; other
    keyword arguments (``policy_id``, ``discount``, ``return_range``, …) go into the
    ``rollout`` metadata record as they are.
    """

    def __init__(
        self,
        env: Any,
        output: Union[str, IO[bytes]],
        encoding: str = "json",
        compression: str = "zstd",
        **metadata: Any,
    ):
        if _gym is None:
            raise ImportError("RecordRollouts needs gymnasium (pip install gymnasium)")
        super().__init__(env)
        spec = getattr(env, "spec", None)
        if spec is not None:
            metadata.setdefault("env_id", spec.id)
            if spec.max_episode_steps is not None:
                metadata.setdefault("max_episode_steps", spec.max_episode_steps)
        self.recorder = RolloutWriter(output, encoding, compression, metadata)
        self._episode = -1
        self._t = 0
        self._obs: Any = None
        self._seed: Optional[int] = None
        self._open = False

    def _end(self, terminated: bool, truncated: bool) -> None:
        if self._open and self._t > 0:
            self.recorder.write_episode(self._episode, self._t, terminated, truncated, self._seed)
        self._open = False

    def reset(self, *, seed: Optional[int] = None, options: Optional[dict] = None):
        if seed is not None:
            _whole("seed", seed, *_I64)  # the summary's int64, refused before the episode
        self._end(False, False)
        obs, info = self.env.reset(seed=seed, options=options)
        self._episode += 1
        self._t = 0
        self._obs = obs
        self._seed = seed
        self._open = True
        return obs, info

    def _flat_observation(self, obs: Any) -> Any:
        space = self.env.observation_space
        if isinstance(space, _gym.spaces.Box):
            return obs
        # Discrete → one-hot, Dict/Tuple → concatenated, as gymnasium flattens them.
        return _gym.spaces.flatten(space, obs)

    def _flat_action(self, action: Any) -> Any:
        space = self.env.action_space
        if isinstance(space, (_gym.spaces.Box, _gym.spaces.Discrete, _gym.spaces.MultiDiscrete)):
            return action  # Discrete: the index as one value
        return _gym.spaces.flatten(space, action)

    def step(self, action: Any):
        if not self._open:
            raise RuntimeError("call reset() before step(), and again after an episode ends")
        obs, reward, terminated, truncated, info = self.env.step(action)
        # Gymnasium allows both flags at once (a terminal state on the time limit's last
        # step); riskcert records one reason per end, and a terminal state wins.
        recorded_truncated = bool(truncated) and not bool(terminated)
        self.recorder.write_step(
            self._episode,
            self._t,
            self._flat_observation(self._obs),
            self._flat_action(action),
            reward,
            terminated,
            recorded_truncated,
        )
        self._t += 1
        self._obs = obs
        if terminated or truncated:
            self._end(bool(terminated), recorded_truncated)
        return obs, reward, terminated, truncated, info

    def close(self) -> None:
        self._end(False, False)
        self.recorder.finish()
        super().close()


def submit(
    path: str,
    url: str,
    *,
    preset: Optional[str] = None,
    params: Optional[Mapping[str, Any]] = None,
    token: Optional[str] = None,
    timeout: float = 300.0,
) -> Tuple[int, Optional[str], Any]:
    """POSTs the MCAP file at ``path`` to ``{url}/jobs`` and returns
    ``(status, Location header, body)`` (the body parsed as JSON when it is JSON).

    ``preset`` and ``params`` become query parameters (``?preset=paper&loss.clip=500000``);
    ``token`` is sent as ``Authorization: Bearer …``. The file is streamed, not read into
    memory. HTTP error statuses are returned, not raised.
    """
    query: Dict[str, str] = {}
    if preset is not None:
        query["preset"] = preset
    for k, v in (params or {}).items():
        query[str(k)] = v if isinstance(v, str) else json.dumps(v)
    target = url.rstrip("/") + "/jobs"
    if query:
        target += "?" + urllib.parse.urlencode(query)
    import os

    size = os.path.getsize(path)
    headers = {"Content-Type": "application/x-mcap", "Content-Length": str(size)}
    if token:
        headers["Authorization"] = "Bearer " + token
    with open(path, "rb") as body:
        request = urllib.request.Request(target, data=body, headers=headers, method="POST")
        try:
            with urllib.request.urlopen(request, timeout=timeout) as response:
                status, location, raw = response.status, response.headers.get("Location"), response.read()
        except urllib.error.HTTPError as e:
            status, location, raw = e.code, e.headers.get("Location"), e.read()
    try:
        parsed: Any = json.loads(raw) if raw else None
    except ValueError:
        parsed = raw.decode("utf-8", "replace")
    return status, location, parsed


def _iter_steps(path: str) -> Iterable[Tuple[str, bytes]]:
    """(topic, data) of every message in an MCAP file (for tests and debugging)."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages():
            yield channel.topic, message.data
