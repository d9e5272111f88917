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

Example (``return_range`` must hold every episode's return before any is seen: Pendulum-v1's
reward per step is at least -(pi^2 + 0.1 * 8^2 + 0.001 * 2^2) = -16.2736044 and at most 0,
so 200 steps give [-3254.72, 0]; ``preset="paper"`` needs at least 22 episodes and a
declared ``loss.clip``)::

    import gymnasium as gym
    from riskcert_recorder import RecordRollouts, submit

    with RecordRollouts(gym.make("Pendulum-v1"), "rollouts.mcap",
                        policy_id="ppo-42", discount=0.99, return_range=(-3255, 0)) as env:
        for episode in range(50):
            obs, info = env.reset(seed=episode)
            done = False
            while not done:
                action = env.action_space.sample()  # the policy's action for obs
                obs, reward, terminated, truncated, info = env.step(action)
                done = terminated or truncated
    # leaving the block finishes the MCAP file, also on an exception (finished episodes kept)
    status, location, body = submit("rollouts.mcap", "http://riskcert:8080", preset="paper",
                                    params={"loss.clip": 500000})

Writing needs the ``mcap`` package (``pip install mcap``, which brings ``zstandard`` and
``lz4``); the wrapper needs ``gymnasium`` and ``numpy``. :func:`submit` and the protobuf
encoders need only the standard library.
"""

from __future__ import annotations

import http.client
import json
import math
import os
import socket
import struct
import threading
import time
import urllib.parse
import warnings
from typing import IO, Any, Dict, Iterable, List, Mapping, Optional, Sequence, Tuple, Union

try:
    import numpy as _np
except ImportError:  # pragma: no cover - the writer works without numpy
    _np = None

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


def _json_key(k: Any) -> str:
    """The key JSON writes for the dict key ``k`` (``1`` → ``"1"``, ``True`` → ``"true"``),
    or a ``TypeError``/``ValueError`` from :mod:`json` for a key it cannot write."""
    return next(iter(json.loads(json.dumps({k: None}, allow_nan=False))))


def _plain(v: Any, name: str) -> Any:
    """``v`` with numpy scalars and arrays turned into their Python values and tuples into
    lists, at any depth, and every dict's keys as JSON writes them. Two keys of one dict that
    JSON would write as one (``1`` and ``"1"``) are a ``ValueError`` naming them (JSON would
    keep the last silently). Anything else is left for :func:`json.dumps` to accept or
    refuse."""
    if v is None or isinstance(v, (str, bool, int, float)):
        return v
    if isinstance(v, Mapping):
        out: Dict[str, Any] = {}
        given: Dict[str, Any] = {}
        for k, x in v.items():
            if not isinstance(k, str) and hasattr(k, "tolist"):  # numpy scalar keys
                k = k.tolist()
            try:
                key = _json_key(k)
            except (TypeError, ValueError) as e:
                raise ValueError("metadata %s: the key %r cannot be written as JSON (%s)" % (name, k, e)) from None
            if key in out:
                raise ValueError(
                    "metadata %s: the keys %r and %r would both be written as the JSON key %s "
                    "(JSON keys are strings), and one would be lost" % (name, given[key], k, json.dumps(key))
                )
            given[key] = k
            out[key] = _plain(x, "%s.%s" % (name, key))
        return out
    if isinstance(v, (list, tuple)):
        return [_plain(x, name) for x in v]
    tolist = getattr(v, "tolist", None)
    if callable(tolist):  # numpy scalars and arrays (nested lists of Python values)
        return _plain(tolist(), name)
    return v


def _metadata_strings(metadata: Mapping[Any, Any]) -> Dict[str, str]:
    """Metadata values as MCAP strings, as riskcert reads them back: a string stays as it is
    unless it would parse as JSON (``"42"``, ``"null"``, ``"[1, 2]"``), which riskcert would
    read as that value, so it is JSON-quoted; anything else is JSON (numpy scalars and arrays
    as their Python values, at any depth). A value JSON cannot hold (NaN, a set, an object)
    is a ``ValueError`` naming the key, and so are two keys that would be written as one
    (``1`` and ``"1"``), at the top or inside a dict."""
    out: Dict[str, str] = {}
    given: Dict[str, Any] = {}
    for k, v in metadata.items():
        key = str(k)
        if key in given:
            raise ValueError(
                "metadata keys %r and %r are both written as %r, and one would be lost" % (given[key], k, key)
            )
        given[key] = k
        if v is None:
            continue
        if isinstance(v, str):
            try:
                json.loads(v)
            except ValueError:
                out[key] = v
            else:
                out[key] = json.dumps(v)
            continue
        plain = _plain(v, repr(key))
        try:
            out[key] = json.dumps(plain, allow_nan=False)
        except (TypeError, ValueError) as e:
            raise ValueError("metadata %r: %r cannot be written as JSON (%s)" % (key, v, e)) from None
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
_F32_MAX = 3.4028234663852886e38
# riskcert refuses an observation beyond this: the value network squares its inputs in
# float32, and a larger value's square overflows there (src/rollout.rs LARGEST_OBSERVATION,
# the float32 nearest 1.8e19, which is this double exactly).
_LARGEST_OBSERVATION = 1.8000000404716257e19


def _bad_value(field: str, value: float, where: str) -> ValueError:
    if math.isfinite(value):
        why = "outside float32's finite range (±%.8g): observations and actions are stored as float32" % _F32_MAX
    else:
        why = "not finite: riskcert needs finite numbers"
    return ValueError("%s: %s is %r, %s" % (where, field, value, why))


def _f32_values(name: str, x: Any, where: str) -> List[float]:
    """A flat list of Python floats (f32 values, exactly) from a scalar, list or array, or a
    ``ValueError`` naming ``name[i]`` and ``where`` for a value that is not finite or does
    not fit a float32 (which would become infinite there)."""
    if _np is not None:
        with _np.errstate(over="ignore", invalid="ignore"):
            wide = _np.asarray(x, dtype=_np.float64).ravel()
            narrow = wide.astype(_np.float32)
        finite = _np.isfinite(narrow)
        if not finite.all():
            i = int(_np.argmin(finite))
            raise _bad_value("%s[%d]" % (name, i), float(wide[i]), where)
        return [float(v) for v in narrow]
    values = [x] if isinstance(x, (int, float)) else list(x)
    out = []
    for i, v in enumerate(values):
        v = float(v)
        try:
            f = struct.unpack("<f", struct.pack("<f", v))[0]
        except OverflowError:  # beyond float32, as numpy's cast would make it inf
            f = math.inf
        if not math.isfinite(f):
            raise _bad_value("%s[%d]" % (name, i), v, where)
        out.append(f)
    return out


_COMPRESSIONS = ("zstd", "lz4", "none")


def _parameters(cls: Any) -> Any:
    """The names of ``cls``'s constructor parameters (older mcap writers lack some)."""
    import inspect

    return inspect.signature(cls.__init__).parameters


class RolloutWriter:
    """Writes rollout steps to an MCAP file following riskcert's convention.

    ``output`` is a path or a binary stream; ``encoding`` is ``"json"`` or ``"protobuf"``;
    ``compression`` is ``"zstd"`` (default), ``"lz4"`` or ``"none"``. ``metadata`` becomes
    the ``rollout`` Metadata record (written when the file is finished, so
    :meth:`set_metadata` may add to it until then).

    Messages go into the file as they are written and reach it with the chunk they are in:
    until :meth:`finish` (or leaving a ``with`` block, also by an exception) the file is not
    readable. A step is written as given; :class:`RecordRollouts` is what holds an episode's
    steps back until the episode ends.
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
            raise ValueError("encoding must be 'json' or 'protobuf', not %r" % (encoding,))
        if compression not in _COMPRESSIONS:
            raise ValueError("compression must be 'zstd', 'lz4' or 'none', not %r" % (compression,))
        _metadata_strings(metadata or {})  # refused now, not when the file is finished
        try:
            from mcap.writer import CompressionType, Writer
        except ImportError as e:
            raise ImportError("writing MCAP needs the mcap package (pip install mcap): %s" % e) from e
        comp = {
            "zstd": CompressionType.ZSTD,
            "lz4": CompressionType.LZ4,
            "none": CompressionType.NONE,
        }[compression]
        self._own = isinstance(output, str)
        self._stream = open(output, "wb") if self._own else output
        # The data-section CRC too (optional in MCAP, off by the writer's default): with it
        # a damaged record between the chunks is refused, not skipped with its steps.
        crc = {"enable_data_crcs": True} if "enable_data_crcs" in _parameters(Writer) else {}
        self._writer = Writer(self._stream, chunk_size=chunk_size, compression=comp, **crc)
        self._writer.start(profile="", library="riskcert-recorder")
        self.encoding = encoding
        self._metadata: Dict[Any, Any] = dict(metadata or {})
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
        _metadata_strings({**self._metadata, **values})
        self._metadata.update(values)

    def _put(self, channel: int, data: bytes) -> None:
        self._sequence += 1
        self._clock += 1
        self._writer.add_message(
            channel, log_time=self._clock, data=data, publish_time=self._clock, sequence=self._sequence
        )

    def _encode_step(
        self,
        episode: int,
        t: int,
        observation: Any,
        action: Any,
        reward: float,
        terminated: bool,
        truncated: bool,
    ) -> bytes:
        """The message :meth:`write_step` would write, checked but not written: a
        ``ValueError`` names what riskcert would refuse (an id out of range, an empty
        observation, a value that is not finite or, in an observation or action, does not
        fit a float32, an observation beyond ±1.8e19, both end flags), with the field, index,
        episode and t."""
        episode, t = _whole("episode", episode, *_U64), _whole("t", t, *_U64)
        where = "step (episode %d, t %d)" % (episode, t)
        obs = _f32_values("observation", observation, where)
        big = next((i for i, v in enumerate(obs) if abs(v) > _LARGEST_OBSERVATION), None)
        if big is not None:
            raise ValueError(
                "%s: observation[%d] is %r, beyond ±1.8e19: riskcert's value network squares its "
                "inputs in float32, where this overflows; rescale the observations"
                % (where, big, obs[big])
            )
        if not obs:
            raise ValueError(
                "%s: the observation is empty (a Box of shape (0,)?): riskcert needs at least one "
                "observation value per step" % where
            )
        act = _f32_values("action", action, where)
        reward = float(reward)
        if not math.isfinite(reward):
            raise _bad_value("reward", reward, where)
        if terminated and truncated:
            raise ValueError(
                "%s: terminated and truncated are both true; riskcert refuses such a step (an "
                "episode ends one way: a terminal state, or a cut such as the time limit)" % where
            )
        if self.encoding == "protobuf":
            return encode_step_protobuf(episode, t, obs, act, reward, bool(terminated), bool(truncated))
        return json.dumps(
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
        """Writes one step message (observation and action are flattened to float32).

        The step is checked first, for both encodings: an id out of range, an empty
        observation, a value that is not finite, or an observation or action value that does
        not fit a float32 (it would become infinite) is a ``ValueError`` naming the field
        (with its index), the episode and t, and nothing is written."""
        self._put(
            self._step_channel,
            self._encode_step(episode, t, observation, action, reward, terminated, truncated),
        )

    def _write_encoded_step(self, data: bytes) -> None:
        """Writes a step message made by :meth:`_encode_step`."""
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

    Each ``reset`` starts an episode (ids 0, 1, 2, …, one per ``reset``); each
    ``step(action)`` records the observation the action was taken in, the action, the
    reward and the end flags. An episode ends when a step returns ``terminated`` or
    ``truncated``; a step that returns both, as Gymnasium allows on a time limit's last
    step, is recorded as terminated only.

    An episode's steps are checked as they come (a step riskcert would refuse is a
    ``ValueError`` at that step, and its episode is dropped) and held in memory until the
    episode ends; only then are they written, with the episode's summary. So an episode
    that never ended is never written, where it would read as one that ended without
    failing: one cut off by ``reset`` or ``close`` is dropped with a warning saying how many
    steps were lost, one cut off by an exception leaving a ``with`` block is dropped
    silently. ``close`` (or leaving the ``with`` block, whatever the reason) finishes the
    file with every finished episode; a run that stops without either leaves an unreadable
    file, so use ``with`` or ``try``/``finally``.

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
        self._pending: List[bytes] = []

    def _end(self, terminated: bool, truncated: bool) -> None:
        """Writes the finished episode: its steps, then its summary."""
        for data in self._pending:
            self.recorder._write_encoded_step(data)
        self.recorder.write_episode(self._episode, self._t, terminated, truncated, self._seed)
        self._pending = []
        self._open = False

    def _drop(self, why: Optional[str]) -> None:
        """Forgets the episode in progress, warning with ``why`` unless it is ``None``."""
        if self._open and self._pending and why is not None:
            warnings.warn(
                "RecordRollouts dropped episode %d's %d step%s: %s before a step returned "
                "terminated or truncated, and an episode whose end is unknown is not recorded "
                "(bound episodes with a time limit, e.g. gym.make(..., max_episode_steps=N), "
                "to have them end truncated)" % (self._episode, len(self._pending), "" if len(self._pending) == 1 else "s", why),
                stacklevel=3,
            )
        self._pending = []
        self._open = False

    def reset(self, *, seed: Optional[int] = None, options: Optional[dict] = None):
        if seed is not None:
            _whole("seed", seed, *_I64)  # the summary's int64, refused before the episode
        self._drop("reset() was called")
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
        try:
            data = self.recorder._encode_step(
                self._episode,
                self._t,
                self._flat_observation(self._obs),
                self._flat_action(action),
                reward,
                terminated,
                recorded_truncated,
            )
        except ValueError:
            self._drop(None)  # the episode cannot be recorded whole; reset() starts the next
            raise
        self._pending.append(data)
        self._t += 1
        self._obs = obs
        if terminated or truncated:
            self._end(bool(terminated), recorded_truncated)
        return obs, reward, terminated, truncated, info

    def close(self) -> None:
        """Drops an episode that has not ended (with a warning), finishes the file with the
        finished ones, and closes the environment."""
        self._drop("close() was called")
        self.recorder.finish()
        super().close()

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> bool:
        if exc_type is not None:
            self._drop(None)  # cut off by the exception, which says why
        self.close()
        return False



# --- submitting -------------------------------------------------------------------------


def _visible_ascii(s: str) -> bool:
    """Whether ``s`` holds only visible ASCII characters (``!`` to ``~``: no space, no
    control character, nothing beyond ASCII)."""
    return all("!" <= c <= "~" for c in s)


class _Deadline:
    """One deadline for a whole :func:`submit` call. A socket timeout bounds each operation
    only (a server sending a byte a second never trips it), so a timer also shuts the
    connection down when the time is up, which ends whatever operation is waiting on it;
    the caller then raises :meth:`error` instead of what that operation raised."""

    def __init__(self, timeout: float):
        self.timeout = timeout
        self._end = time.monotonic() + timeout
        self._lock = threading.Lock()
        self._sock: Optional[socket.socket] = None
        self._expired = False
        self._stopped = False
        self._timer = threading.Timer(timeout, self._expire)
        self._timer.daemon = True
        self._timer.start()

    def _expire(self) -> None:
        with self._lock:
            if not self._stopped:
                self._expired = True
                self._shutdown()

    def _shutdown(self) -> None:
        if self._sock is not None:
            try:
                # socket.socket's own shutdown, also for an SSLSocket: it acts on the file
                # descriptor, not on the TLS state another thread is using.
                socket.socket.shutdown(self._sock, socket.SHUT_RDWR)
            except OSError:
                pass

    def watch(self, sock: Optional[socket.socket]) -> None:
        """Makes ``sock`` the socket shut down at the deadline (``None``: none)."""
        with self._lock:
            self._sock = sock
            if self._expired:
                self._shutdown()

    def left(self) -> float:
        """The seconds left, or the :meth:`error` when none are."""
        left = self._end - time.monotonic()
        if left <= 0 or self._expired:
            raise self.error()
        return left

    def error(self) -> TimeoutError:
        return TimeoutError(
            "submit did not finish within timeout=%g s (connecting, uploading and reading the "
            "answer, all together)" % self.timeout
        )

    def stop(self) -> bool:
        """Stops the timer and returns whether the deadline had passed (which then no longer
        changes)."""
        self._timer.cancel()
        with self._lock:
            self._stopped = True
            self._sock = None
            return self._expired


def _resolve(host: str, port: int, deadline: _Deadline) -> list:
    """``socket.getaddrinfo`` within the deadline (it has no timeout of its own)."""
    found: Dict[str, Any] = {}

    def run() -> None:
        try:
            found["infos"] = socket.getaddrinfo(host, port, 0, socket.SOCK_STREAM)
        except Exception as e:  # handed to the caller
            found["error"] = e

    worker = threading.Thread(target=run, name="riskcert-submit-resolve", daemon=True)
    worker.start()
    worker.join(deadline.left())
    if worker.is_alive():
        raise deadline.error()
    if "error" in found:
        raise found["error"]
    return found["infos"]


class _Connection(http.client.HTTPConnection):
    """An HTTP or HTTPS connection whose connect (name resolution, TCP, TLS handshake)
    keeps to a :class:`_Deadline`, and whose socket the deadline shuts down."""

    def __init__(self, host: str, port: int, https: bool, deadline: _Deadline):
        super().__init__(host, port)
        self._https = https
        self._deadline = deadline

    def connect(self) -> None:
        d = self._deadline
        error: Optional[OSError] = None
        sock = None
        for family, kind, proto, _name, address in _resolve(self.host, self.port, d):
            sock = socket.socket(family, kind, proto)
            d.watch(sock)
            try:
                sock.settimeout(d.left())
                sock.connect(address)
                break
            except (socket.timeout, TimeoutError):
                d.watch(None)
                sock.close()
                raise
            except OSError as e:  # refused: try the next address
                d.watch(None)
                sock.close()
                error, sock = e, None
        if sock is None:
            raise error or OSError("no address found for %r" % self.host)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        if self._https:
            import ssl

            sock = ssl.create_default_context().wrap_socket(
                sock, server_hostname=self.host, do_handshake_on_connect=False
            )
            d.watch(sock)
            sock.settimeout(d.left())
            sock.do_handshake()
        self.sock = sock


def _post(
    conn: _Connection, deadline: _Deadline, target: str, headers: Mapping[str, str], body: IO[bytes], size: int
) -> Tuple[int, Optional[str], bytes]:
    """Sends the request and reads the answer: ``(status, Location, raw body)``."""
    conn.connect()
    sock = conn.sock  # kept: the connection lets go of it once the answer has begun
    cut: Optional[OSError] = None  # why sending stopped early, if it did
    try:
        sock.settimeout(deadline.left())
        conn.putrequest("POST", target, skip_accept_encoding=True)
        for k, v in headers.items():
            conn.putheader(k, v)
        conn.endheaders()
    except (socket.timeout, TimeoutError):
        raise
    except OSError as e:  # the server closed the connection (BrokenPipeError, reset)
        cut = e
    remaining = size
    while cut is None and remaining > 0:
        chunk = body.read(min(remaining, 1 << 16))
        if not chunk:
            raise OSError("the file got shorter while it was being sent")
        try:
            sock.settimeout(deadline.left())
            conn.send(chunk)
        except (socket.timeout, TimeoutError):
            raise
        except OSError as e:
            cut = e
        remaining -= len(chunk)
    # A server that refuses a request early (a token it does not accept, an upload over its
    # size limit) answers before reading the body and closes the connection, which breaks
    # the upload: its answer may still be there to read.
    try:
        sock.settimeout(deadline.left())
        response = conn.getresponse()
    except (socket.timeout, TimeoutError):
        raise
    except (OSError, http.client.HTTPException):
        if cut is None:
            raise
        raise ConnectionError(
            "the server closed the connection before the upload finished, without an answer "
            "(%s): it likely refused the request early (a token it does not accept, a size "
            "limit)" % (cut.strerror or type(cut).__name__)
        ) from None
    try:
        sock.settimeout(deadline.left())
        raw = response.read()
    except http.client.IncompleteRead as e:
        if cut is None:
            raise
        raw = e.partial  # the status is the answer; the body was cut with the connection
    finally:
        response.close()
    return response.status, response.headers.get("Location"), raw


def submit(
    path: str,
    url: str,
    *,
    preset: Optional[str] = None,
    params: Optional[Mapping[str, Any]] = None,
    token: Optional[str] = None,
    idempotency_key: Optional[str] = None,
    timeout: float = 300.0,
) -> Tuple[int, Optional[str], Any]:
    """POSTs the MCAP file at ``path`` to ``{url}/jobs`` and returns
    ``(status, Location header, body)`` (the body parsed as JSON when it is JSON).

    ``preset`` and ``params`` become query parameters (``?preset=paper&loss.clip=500000``).
    ``token`` is sent as ``Authorization: Bearer …``, stripped of surrounding whitespace (a
    token read from a file keeps its newline); a token that then holds anything but visible
    ASCII is a ``ValueError`` (which does not show it), and an empty one sends no header.
    ``idempotency_key`` (1 to 255 visible ASCII characters) is sent as ``Idempotency-Key``:
    the server answers a request repeated with the same key, bytes and settings with the
    job it made the first time, so a call whose answer was lost (a timeout, a broken
    connection) can be repeated with the same key without making a second job.

    ``timeout`` (seconds, 300 by default) is a deadline for the whole call: connecting,
    uploading and reading the answer together; past it, ``TimeoutError``. The file is
    streamed, not read into memory. HTTP error statuses are returned, not raised, and so
    are redirects: a ``3xx`` is never followed (the token and the file go to ``url`` only),
    it is returned with its Location. A server that refuses the request before the upload
    ends (``401``, ``403``, ``413``) and closes the connection still has its answer
    returned; when there is none to read, ``ConnectionError``. The connection goes to
    ``url`` directly (proxy environment variables are not used).
    """
    parts = urllib.parse.urlsplit(url)
    if parts.scheme not in ("http", "https") or not parts.hostname:
        raise ValueError("url must be http://HOST[:PORT][/PATH] or https://…")
    if parts.username is not None or parts.password is not None:
        raise ValueError("url must not hold credentials: pass token=")
    if parts.query or parts.fragment:
        raise ValueError("url must not have a query or a fragment: settings go in preset= and params=")
    port = parts.port or (443 if parts.scheme == "https" else 80)
    if isinstance(timeout, bool) or not isinstance(timeout, (int, float)) or not 0 < timeout < math.inf:
        raise ValueError("timeout must be a positive number of seconds, not %r" % (timeout,))
    query: Dict[str, str] = {}
    if preset is not None:
        query["preset"] = preset
    for k, v in (params or {}).items():
        query[str(k)] = v if isinstance(v, str) else json.dumps(v)
    target = parts.path.rstrip("/") + "/jobs"
    if query:
        target += "?" + urllib.parse.urlencode(query)
    headers = {
        "Content-Type": "application/x-mcap",
        "User-Agent": "riskcert-recorder",
        "Connection": "close",
    }
    if token is not None:
        if not isinstance(token, str):
            raise TypeError("token must be a str, not %s" % type(token).__name__)
        token = token.strip()
        if not _visible_ascii(token):
            raise ValueError(
                "token must be visible ASCII characters once surrounding whitespace is stripped "
                "(no space, control character or non-ASCII character inside); the token given "
                "is not (it is not shown here)"
            )
        if token:
            headers["Authorization"] = "Bearer " + token
    if idempotency_key is not None:
        if not isinstance(idempotency_key, str) or not 1 <= len(idempotency_key) <= 255 or not _visible_ascii(
            idempotency_key
        ):
            raise ValueError(
                "idempotency_key must be 1 to 255 visible ASCII characters (no space), not %.80r"
                % (idempotency_key,)
            )
        headers["Idempotency-Key"] = idempotency_key

    with open(path, "rb") as body:
        size = os.fstat(body.fileno()).st_size
        headers["Content-Length"] = str(size)
        deadline = _Deadline(timeout)
        conn = _Connection(parts.hostname, port, parts.scheme == "https", deadline)
        try:
            status, location, raw = _post(conn, deadline, target, headers, body, size)
        except Exception as e:
            if deadline.stop() or isinstance(e, (socket.timeout, TimeoutError)):
                raise deadline.error() from None
            raise
        finally:
            expired = deadline.stop()
            conn.close()
        if expired:  # the answer may have been cut short by the deadline
            raise deadline.error()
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
