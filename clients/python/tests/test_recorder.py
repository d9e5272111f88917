"""Tests of the recorder: python3 -m unittest discover -s clients/python/tests

Each test that needs gymnasium, numpy or mcap is skipped without it; the submit and protobuf
tests need only the standard library. The Rust suite (mcap::python_recorder_output_ingests)
reads the files this recorder writes.
"""

import http.server
import json
import math
import os
import re
import socket
import sys
import tempfile
import threading
import time
import unittest
import warnings
from unittest import mock

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, ".."))
ROOT = os.path.join(HERE, "..", "..", "..")

import riskcert_recorder as rr  # noqa: E402 - needs only the standard library

try:
    import numpy as np
except ImportError:  # pragma: no cover
    np = None
try:
    import gymnasium as gym
except ImportError:  # pragma: no cover
    gym = None
try:
    from mcap.reader import make_reader
except ImportError:  # pragma: no cover
    make_reader = None

needs_mcap = unittest.skipIf(make_reader is None, "needs mcap")
needs_numpy = unittest.skipIf(np is None, "needs numpy")
needs_gym = unittest.skipIf(gym is None or np is None or make_reader is None, "needs gymnasium, numpy and mcap")


def messages(path):
    with open(path, "rb") as f:
        reader = make_reader(f)
        out = [(c.topic, c.message_encoding, s.encoding if s else "", m.data) for s, c, m in reader.iter_messages()]
    with open(path, "rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    return out, meta


def json_messages(path, topic):
    return [json.loads(d) for t, _, _, d in messages(path)[0] if t == topic]


def scratch(name):
    d = tempfile.mkdtemp()
    return os.path.join(d, name)


def upload_file(size=100, name="up.mcap"):
    path = scratch(name)
    with open(path, "wb") as f:
        f.write(b"\x89MCAP0\r\n" + bytes(range(256)) * (size // 256) + b"x" * (size % 256))
    return path


if gym is not None and np is not None:

    class Toy(gym.Env):
        """Box observation (1,) counting the steps; ends terminated at step `end` (None: never)."""

        observation_space = gym.spaces.Box(-1e6, 1e6, (1,), np.float32)
        action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

        def __init__(self, end=None, shape=(1,)):
            self.end = end
            self.observation_space = gym.spaces.Box(-1e6, 1e6, shape, np.float32)

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            self.t = 0
            return np.zeros(self.observation_space.shape, np.float32), {}

        def step(self, action):
            self.t += 1
            obs = np.full(self.observation_space.shape, self.t, np.float32)
            return obs, 1.0, self.end is not None and self.t == self.end, False, {}


class RecorderTest(unittest.TestCase):
    def record(self, encoding, episodes=3, steps=10):
        path = scratch(f"p-{encoding}.mcap")
        env = rr.RecordRollouts(
            gym.make("Pendulum-v1", max_episode_steps=steps), path, encoding=encoding,
            policy_id="p", discount=0.99, return_range=(-200, 0),
        )
        for e in range(episodes):
            env.reset(seed=e)
            done = False
            while not done:
                _, _, term, trunc, _ = env.step(np.array([0.5], dtype=np.float32))
                done = term or trunc
        env.close()
        return path

    @needs_gym
    def test_json_file_follows_the_convention(self):
        msgs, meta = messages(self.record("json"))
        steps = [json.loads(d) for t, enc, senc, d in msgs if t == rr.STEP_TOPIC]
        self.assertEqual(len(steps), 30)
        self.assertTrue(all(enc == "json" and senc == "jsonschema" for t, enc, senc, _ in msgs))
        self.assertEqual([s["t"] for s in steps[:11]], list(range(10)) + [0])
        self.assertEqual([s["episode"] for s in steps[::10]], [0, 1, 2])
        self.assertTrue(steps[9]["truncated"] and not steps[8]["truncated"])
        self.assertEqual(len(steps[0]["observation"]), 3)
        self.assertEqual(steps[0]["action"], [0.5])
        summaries = [json.loads(d) for t, _, _, d in msgs if t == rr.EPISODE_TOPIC]
        self.assertEqual(summaries[1], {"episode": 1, "steps": 10, "terminated": False, "truncated": True, "seed": 1})
        m = meta["rollout"]
        self.assertEqual(m["env_id"], "Pendulum-v1")
        self.assertEqual(json.loads(m["max_episode_steps"]), 10)
        self.assertEqual(json.loads(m["return_range"]), [-200, 0])
        self.assertEqual(m["policy_id"], "p")

    @needs_gym
    def test_protobuf_file_has_the_descriptor(self):
        msgs, _ = messages(self.record("protobuf", episodes=1, steps=3))
        self.assertEqual({(t, enc, senc) for t, enc, senc, _ in msgs},
                         {(rr.STEP_TOPIC, "protobuf", "protobuf"), (rr.EPISODE_TOPIC, "protobuf", "protobuf")})
        with open(self.record("protobuf", episodes=1, steps=3), "rb") as f:
            schemas = {s.name: s.data for s, _, _ in make_reader(f).iter_messages()}
        self.assertEqual(schemas[rr.STEP_SCHEMA_NAME], bytes.fromhex(rr.FILE_DESCRIPTOR_SET_HEX))

    def test_protobuf_encoding(self):
        # Step{episode 1, t 2, observation [1.0], action [], reward -0.0, terminated}
        b = rr.encode_step_protobuf(1, 2, [1.0], [], -0.0, True, False)
        self.assertEqual(b.hex(), "0801" "1002" "1a04" "0000803f" "29" "0000000000000080" "3001")
        self.assertEqual(rr.encode_episode_protobuf(0, 5, False, True, -1).hex(),
                         "1005" "2001" "28" "ffffffffffffffffff01")

    def test_json_schemas_match_the_rust_ones(self):
        source = os.path.join(ROOT, "src", "ingest", "mcap", "proto.rs")
        if not os.path.exists(source):
            self.skipTest(f"needs riskcert's sources ({os.path.normpath(source)} is not there: a copy of the client alone)")
        with open(source) as f:
            text = f.read()
        step, episode = re.findall(r'r#"(\{.*?\})"#', text, re.S)[:2]
        self.assertEqual(json.loads(step), rr.STEP_JSON_SCHEMA)
        self.assertEqual(json.loads(episode), rr.EPISODE_JSON_SCHEMA)

    def test_the_examples_in_the_docs_hold(self):
        # The README's and the module's example run Pendulum-v1 (200 steps) with
        # preset="paper": enough episodes for its portions, a declared loss.clip, and a
        # return_range that is a bound known before any episode (the least reward per step
        # times the steps). The README's example was run against `riskcert serve`.
        max_speed, max_torque, steps = 8.0, 2.0, 200
        if gym is not None:
            env = gym.make("Pendulum-v1")
            max_speed, max_torque, steps = env.unwrapped.max_speed, env.unwrapped.max_torque, env.spec.max_episode_steps
            env.close()
        least = -(math.pi ** 2 + 0.1 * max_speed ** 2 + 0.001 * max_torque ** 2) * steps
        with open(os.path.join(HERE, "..", "README.md")) as f:
            readme = re.search(r"```python\n(.*?)```", f.read(), re.S).group(1)
        for name, text in [("README.md", readme), ("the module docstring", rr.__doc__)]:
            with self.subTest(name):
                self.assertIn('gym.make("Pendulum-v1")', text)
                self.assertIn('preset="paper"', text)
                self.assertIn('params={"loss.clip": 500000}', text, "preset=paper needs a declared loss.clip")
                episodes = int(re.search(r"for episode in range\((\d+)\)", text).group(1))
                self.assertGreaterEqual(episodes, 22, "preset=paper needs at least 22 episodes")
                lo, hi = map(float, re.search(r"return_range=[\[(](-?[\d.]+), (-?[\d.]+)[\])]", text).groups())
                self.assertLessEqual(lo, least)
                self.assertGreaterEqual(hi, 0.0)

    @needs_gym
    def test_discrete_spaces_are_flattened(self):
        path = scratch("f.mcap")
        env = rr.RecordRollouts(gym.make("FrozenLake-v1", max_episode_steps=5), path)
        env.reset(seed=0)
        done = False
        while not done:
            _, _, term, trunc, _ = env.step(1)
            done = term or trunc
        env.close()
        msgs, _ = messages(path)
        first = json.loads(next(d for t, _, _, d in msgs if t == rr.STEP_TOPIC))
        self.assertEqual(len(first["observation"]), 16)  # one-hot of 16 states
        self.assertEqual(first["observation"][0], 1.0)
        self.assertEqual(first["action"], [1.0])

    @needs_gym
    def test_a_terminal_step_at_the_time_limit_is_recorded_as_terminated(self):
        # Gymnasium lets a step return terminated and truncated both true (CartPole's pole
        # falling on its 500th step); riskcert's convention has one reason per end, and a
        # terminal state wins: its value is 0 whatever the time limit.
        path = scratch("both.mcap")
        inner = gym.wrappers.TimeLimit(Toy(end=3), max_episode_steps=3)
        env = rr.RecordRollouts(inner, path)
        env.reset(seed=0)
        flags = []
        done = False
        while not done:
            _, _, term, trunc, _ = env.step(np.zeros(1, np.float32))
            flags.append((term, trunc))
            done = term or trunc
        env.close()
        self.assertEqual(flags[-1], (True, True), "the env itself returns both")
        steps = json_messages(path, rr.STEP_TOPIC)
        ends = json_messages(path, rr.EPISODE_TOPIC)
        self.assertEqual((steps[-1]["terminated"], steps[-1]["truncated"]), (True, False))
        self.assertEqual((ends[0]["terminated"], ends[0]["truncated"]), (True, False))

    def run_episodes(self, env, episodes, steps_each):
        for e in range(episodes):
            env.reset(seed=e)
            for _ in range(steps_each):
                env.step(np.zeros(1, np.float32))

    @needs_gym
    def test_an_unfinished_episode_is_never_written(self):
        # Two finished episodes (3 steps, truncated by the time limit), then one cut off after
        # 2 steps: by an exception in a with block, in a try/finally, by close or by reset.
        def env_at(path):
            return rr.RecordRollouts(gym.wrappers.TimeLimit(Toy(), max_episode_steps=3), path)

        def check(path, episodes=(0, 1)):
            steps = json_messages(path, rr.STEP_TOPIC)
            ends = json_messages(path, rr.EPISODE_TOPIC)
            self.assertEqual([(s["episode"], s["t"]) for s in steps], [(e, t) for e in episodes for t in range(3)])
            self.assertEqual([(e["episode"], e["steps"], e["terminated"], e["truncated"]) for e in ends],
                             [(e, 3, False, True) for e in episodes])

        class Interrupted(Exception):
            pass

        path = scratch("with.mcap")
        with warnings.catch_warnings(record=True) as seen:
            warnings.simplefilter("always")
            with self.assertRaises(Interrupted):
                with env_at(path) as env:
                    self.run_episodes(env, 2, 3)
                    self.run_episodes(env, 1, 2)
                    raise Interrupted
        check(path)
        self.assertEqual([str(w.message) for w in seen], [], "the exception says why; no warning")

        path = scratch("finally.mcap")
        with warnings.catch_warnings(record=True) as seen:
            warnings.simplefilter("always")
            with self.assertRaises(Interrupted):
                env = env_at(path)
                try:
                    self.run_episodes(env, 2, 3)
                    self.run_episodes(env, 1, 2)
                    raise Interrupted
                finally:
                    env.close()
        check(path)

        path = scratch("close.mcap")
        env = env_at(path)
        self.run_episodes(env, 2, 3)
        env.reset(seed=2)
        env.step(np.zeros(1, np.float32))
        env.step(np.zeros(1, np.float32))
        with self.assertWarns(UserWarning) as w:
            env.close()
        self.assertIn("dropped episode 2's 2 steps", str(w.warning))
        self.assertIn("close()", str(w.warning))
        check(path)

        path = scratch("reset.mcap")
        env = env_at(path)
        self.run_episodes(env, 1, 3)
        env.reset(seed=1)
        env.step(np.zeros(1, np.float32))
        with self.assertWarns(UserWarning) as w:
            env.reset(seed=2)  # episode 1 cut off: dropped, its id not reused
        self.assertIn("dropped episode 1's 1 step:", str(w.warning))
        self.assertIn("reset()", str(w.warning))
        for _ in range(3):
            env.step(np.zeros(1, np.float32))
        env.close()
        check(path, episodes=(0, 2))

    @needs_mcap
    def test_the_data_section_crc_is_written(self):
        """The Data End record's CRC is set (the mcap writer leaves it 0 by default), so a
        damaged record between the chunks is refused instead of skipped with its steps."""
        path = scratch("crc.mcap")
        w = rr.RolloutWriter(path, encoding="json")
        w.write_step(0, 0, [0.0], [0.0], 1.0, True, False)
        w.finish()
        with open(path, "rb") as f:
            data = f.read()
        # Footer: opcode, length, summary_start, summary_offset_start, summary_crc; magic.
        footer = data[-8 - 29 :]
        self.assertEqual(footer[0], 0x02)
        summary_start = int.from_bytes(footer[9:17], "little")
        # Data End (opcode 0x0F, length 4, data_section_crc) ends where the summary starts.
        data_end = data[summary_start - 13 : summary_start]
        self.assertEqual(data_end[0], 0x0F)
        self.assertNotEqual(int.from_bytes(data_end[9:13], "little"), 0)

    @needs_mcap
    def test_non_finite_values_are_refused_naming_the_step(self):
        for encoding in ["json", "protobuf"]:
            for numpy in ([True, False] if np is not None else [False]):
                with self.subTest(encoding=encoding, numpy=numpy), mock.patch.object(rr, "_np", rr._np if numpy else None):
                    path = scratch("x.mcap")
                    w = rr.RolloutWriter(path, encoding=encoding)
                    for obs, act, reward, field in [
                        ([0.0, float("nan")], [0.0], 0.0, "observation[1] is nan"),
                        ([0.0, 1.0], [1e39], 0.0, "action[0] is 1e+39, outside float32's finite range"),
                        ([0.0, -3.5e38], [0.0], 0.0, "observation[1] is -3.5e+38, outside float32's"),
                        ([0.0, 1.0], [float("-inf")], 0.0, "action[0] is -inf"),
                        # finite in float32, but beyond what the value network can square
                        ([0.0, -2e19], [0.0], 0.0, "observation[1] is -1.99999"),
                        ([0.0, 1.0], [0.0], float("inf"), "reward is inf"),
                    ]:
                        with self.assertRaises(ValueError) as e:
                            w.write_step(2, 5, obs, act, reward, False, False)
                        self.assertIn(field, str(e.exception))
                        self.assertIn("episode 2, t 5", str(e.exception))
                    # both end flags, which riskcert refuses, are refused here too
                    with self.assertRaises(ValueError) as e:
                        w.write_step(2, 5, [0.0], [0.0], 0.0, True, True)
                    self.assertIn("terminated and truncated are both true", str(e.exception))
                    # an observation up to 1.8e19 and an action up to float32's largest are
                    # fine, and a reward is a double
                    w.write_step(0, 0, [1.8e19, 1.0], [3.4028234663852886e38], 1e300, True, False)
                    w.finish()
                    with open(path, "rb") as f:
                        steps = [m.data for _, c, m in make_reader(f).iter_messages() if c.topic == rr.STEP_TOPIC]
                    self.assertEqual(len(steps), 1, "a refused step writes nothing")

    @needs_mcap
    def test_metadata_is_checked_when_given_and_read_back_as_given(self):
        path = scratch("m.mcap")
        # JSON cannot hold these: refused when given, not when the file is finished (which
        # used to lose the whole recording).
        for bad in [float("nan"), {1, 2}, object(), [1, float("inf")]]:
            with self.assertRaises(ValueError):
                rr.RolloutWriter(path, metadata={"discount": bad})
        w = rr.RolloutWriter(path, metadata={"discount": 0.5, "return_range": [0, 10]})
        with self.assertRaises(ValueError):
            w.set_metadata(note=float("inf"))
        # Strings that look like JSON stay strings; riskcert reads back what was given.
        w.set_metadata(policy_id="42", env_id="null", note="[1, 2]", algorithm="SAC")
        w.write_step(0, 0, [1.0], [0.0], 1.0, True, False)
        w.finish()
        with open(path, "rb") as f:
            meta = next(make_reader(f).iter_metadata()).metadata
        self.assertEqual(json.loads(meta["discount"]), 0.5)
        self.assertEqual(json.loads(meta["return_range"]), [0, 10])
        self.assertEqual(json.loads(meta["policy_id"]), "42")
        self.assertEqual(json.loads(meta["env_id"]), "null")
        self.assertEqual(json.loads(meta["note"]), "[1, 2]")
        self.assertEqual(meta["algorithm"], "SAC")

    @needs_mcap
    @needs_numpy
    def test_numpy_metadata_becomes_python_values_at_any_depth(self):
        path = scratch("n.mcap")
        w = rr.RolloutWriter(path, metadata={
            "discount": np.float32(0.5),
            "return_range": (np.float32(0), np.float32(500)),
            "max_episode_steps": np.int64(500),
            "bounds": [np.int64(0), np.int64(500)],
            "cfg": {"lo": np.int64(1), "on": np.bool_(True), "w": np.arange(3), "deep": [{"x": (np.float64(0.25),)}]},
            "grid": np.array([[1, 2], [3, 4]]),
        })
        w.write_step(0, 0, [1.0], [0.0], 1.0, True, False)
        w.finish()
        with open(path, "rb") as f:
            meta = {k: json.loads(v) for k, v in next(make_reader(f).iter_metadata()).metadata.items()}
        self.assertEqual(meta, {
            "discount": 0.5,
            "return_range": [0.0, 500.0],
            "max_episode_steps": 500,
            "bounds": [0, 500],
            "cfg": {"lo": 1, "on": True, "w": [0, 1, 2], "deep": [{"x": [0.25]}]},
            "grid": [[1, 2], [3, 4]],
        })

    def test_metadata_keys_that_json_would_merge_are_refused(self):
        # JSON keys are strings: 1 and "1" (or True and "true") would become one key, the
        # last value winning silently. Refused before anything is opened.
        path = scratch("k.mcap")
        for metadata, named in [
            ({"cfg": {1: "a", "1": "b"}}, "'cfg'"),
            ({"cfg": {"inner": [{True: 0, "true": 1}]}}, "'cfg'.inner"),
            ({1: "a", "1": "b"}, "1"),
        ]:
            with self.subTest(metadata=metadata):
                with self.assertRaises(ValueError) as e:
                    rr.RolloutWriter(path, metadata=metadata)
                self.assertIn(named, str(e.exception))
                self.assertIn("one would be lost", str(e.exception))
        self.assertFalse(os.path.exists(path))
        self.assertEqual(json.loads(rr._metadata_strings({"cfg": {1: "a", 2.5: "b", None: "c"}})["cfg"]),
                         {"1": "a", "2.5": "b", "null": "c"})

    @needs_mcap
    def test_set_metadata_refuses_a_key_that_merges_with_one_given_before(self):
        w = rr.RolloutWriter(scratch("s.mcap"), metadata={1: "a"})
        with self.assertRaises(ValueError):
            w.set_metadata(**{"1": "b"})
        w.set_metadata(policy_id="p")
        w.finish()

    def test_bad_encoding_or_compression_is_a_value_error(self):
        path = scratch("c.mcap")
        with self.assertRaises(ValueError) as e:
            rr.RolloutWriter(path, compression="gzip")
        self.assertIn("'zstd', 'lz4' or 'none'", str(e.exception))
        self.assertIn("'gzip'", str(e.exception))
        with self.assertRaises(ValueError) as e:
            rr.RolloutWriter(path, encoding="cbor")
        self.assertIn("'json' or 'protobuf'", str(e.exception))
        self.assertFalse(os.path.exists(path))

    @needs_mcap
    def test_an_empty_observation_is_refused(self):
        w = rr.RolloutWriter(scratch("e.mcap"))
        with self.assertRaises(ValueError) as e:
            w.write_step(0, 0, [], [0.0], 1.0, True, False)
        self.assertIn("observation is empty", str(e.exception))
        w.write_step(0, 0, [1.0], [], 1.0, True, False)  # an action may be empty
        w.finish()

    @needs_gym
    def test_a_box_observation_of_shape_0_is_refused_at_the_first_step(self):
        path = scratch("zero.mcap")
        env = rr.RecordRollouts(gym.wrappers.TimeLimit(Toy(shape=(0,)), max_episode_steps=3), path)
        env.reset(seed=0)
        with self.assertRaises(ValueError) as e:
            env.step(np.zeros(1, np.float32))
        self.assertIn("observation is empty", str(e.exception))
        self.assertIn("episode 0, t 0", str(e.exception))
        with self.assertRaises(RuntimeError):  # the episode was dropped: reset() first
            env.step(np.zeros(1, np.float32))
        env.close()
        self.assertEqual(json_messages(path, rr.STEP_TOPIC), [])

    @needs_mcap
    def test_ids_and_seeds_outside_their_integer_types_are_refused(self):
        for encoding in ["json", "protobuf"]:
            w = rr.RolloutWriter(scratch("s.mcap"), encoding=encoding)
            for bad in [2**64, -1, 1.5, True]:
                with self.assertRaises(ValueError):
                    w.write_step(bad, 0, [1.0], [0.0], 1.0, False, False)
            with self.assertRaises(ValueError):
                w.write_episode(0, 1, True, False, seed=2**63)
            with self.assertRaises(ValueError):
                w.write_episode(0, 1, True, False, seed=-(2**63) - 1)
            w.write_episode(0, 1, True, False, seed=-(2**63))
            w.finish()

    @needs_gym
    def test_a_reset_seed_outside_int64_is_refused(self):
        env = rr.RecordRollouts(gym.make("CartPole-v1"), scratch("c.mcap"))
        with self.assertRaises(ValueError):
            env.reset(seed=2**64 + 3)
        env.close()


# --- submit -----------------------------------------------------------------------------


class Recording(http.server.BaseHTTPRequestHandler):
    """Answers every POST with `answer` (status, headers, body) after reading the body, and
    records each request in `seen` (a list on the server)."""

    def handle_any(self):
        length = int(self.headers.get("Content-Length") or 0)
        body = self.rfile.read(length)
        self.server.seen.append({"method": self.command, "path": self.path, "headers": dict(self.headers), "body": body})
        status, headers, payload = self.server.answer
        self.send_response(status)
        for k, v in headers.items():
            self.send_header(k, v)
        self.send_header("Content-Length", str(len(payload)))
        self.end_headers()
        self.wfile.write(payload)

    do_POST = do_GET = do_PUT = handle_any

    def log_message(self, *args):
        pass


class Server:
    """An HTTP server on an ephemeral port of 127.0.0.1, in a thread."""

    def __init__(self, answer=(202, {"Location": "/jobs/j1", "Content-Type": "application/json"},
                               b'{"id": "j1", "status": "queued"}')):
        self.httpd = http.server.HTTPServer(("127.0.0.1", 0), Recording)
        self.httpd.seen = []
        self.httpd.answer = answer
        self.url = f"http://127.0.0.1:{self.httpd.server_port}"
        self.thread = threading.Thread(target=self.httpd.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)

    @property
    def seen(self):
        return self.httpd.seen

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.httpd.shutdown()
        self.httpd.server_close()


class RawServer:
    """A TCP server on 127.0.0.1 whose one connection `handler(conn, stop)` serves, in a
    thread, with a small receive buffer so that an unread upload fills it soon; `stop` (an
    Event) is set when the test is done with the server."""

    def __init__(self, handler):
        self.sock = socket.socket()
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(4)
        self.url = "http://127.0.0.1:%d" % self.sock.getsockname()[1]
        self.handler = handler
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self.run, daemon=True)

    def run(self):
        try:
            conn, _ = self.sock.accept()
        except OSError:
            return
        with conn:
            try:
                self.handler(conn, self.stop)
            except OSError:
                pass

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.stop.set()
        self.sock.close()
        self.thread.join(5)


def read_head(conn, stop=None):
    """Reads up to the end of the request's headers (a `RawServer` handler by itself: one
    that answers nothing and closes, leaving the upload unread)."""
    data = b""
    while b"\r\n\r\n" not in data:
        got = conn.recv(4096)
        if not got:
            break
        data += got
    return data


class SubmitTest(unittest.TestCase):
    def test_submit_posts_the_file(self):
        path = upload_file(70000)
        with Server() as server:
            status, location, body = rr.submit(path, server.url, preset="paper", params={"loss.clip": 500000}, token="t0k")
        self.assertEqual((status, location, body), (202, "/jobs/j1", {"id": "j1", "status": "queued"}))
        [seen] = server.seen
        self.assertEqual(seen["path"], "/jobs?preset=paper&loss.clip=500000")
        self.assertEqual(seen["headers"]["Content-Type"], "application/x-mcap")
        self.assertEqual(seen["headers"]["Authorization"], "Bearer t0k")
        self.assertNotIn("Idempotency-Key", seen["headers"])
        with open(path, "rb") as f:
            self.assertEqual(seen["body"], f.read())

    def test_error_statuses_are_returned(self):
        problem = b'{"status": 422, "detail": "at least 22 episodes are needed"}'
        with Server((422, {"Content-Type": "application/problem+json"}, problem)) as server:
            self.assertEqual(rr.submit(upload_file(), server.url + "/"),
                             (422, None, {"status": 422, "detail": "at least 22 episodes are needed"}))
            self.assertEqual(server.seen[0]["path"], "/jobs")

    def test_the_token_is_stripped_and_never_shown(self):
        path = upload_file()
        with Server() as server:
            for token in ["s3cret-token\n", " s3cret-token\r\n", "\ts3cret-token\r"]:
                self.assertEqual(rr.submit(path, server.url, token=token)[0], 202)
            self.assertEqual([s["headers"]["Authorization"] for s in server.seen], ["Bearer s3cret-token"] * 3)
            for token in ["s3cret\x00token", "s3cret token", "s3cret\ntoken", "s3cr\u00e9t-token", "s3cr\u20act-token",
                          "Bearer s3cret"]:
                with self.subTest(token=token):
                    with self.assertRaises(ValueError) as e:
                        rr.submit(path, server.url, token=token)
                    for shown in [str(e.exception), repr(e.exception), repr(e.exception.__context__),
                                  repr(e.exception.__cause__)]:
                        self.assertNotIn("s3cr", shown)
            self.assertEqual(len(server.seen), 3, "a refused token sends nothing")
            self.assertEqual(rr.submit(path, server.url, token=" \n")[0], 202)
            self.assertNotIn("Authorization", server.seen[-1]["headers"], "an empty token sends no header")

    def test_redirects_are_returned_not_followed(self):
        path = upload_file()
        with Server() as elsewhere:
            for code in [301, 302, 303, 307, 308]:
                with self.subTest(code=code):
                    answer = (code, {"Location": elsewhere.url + "/jobs", "Content-Type": "text/plain"}, b"moved")
                    with Server(answer) as server:
                        got = rr.submit(path, server.url, token="s3cret")
                    self.assertEqual(got, (code, elsewhere.url + "/jobs", "moved"))
                    self.assertEqual(len(server.seen), 1)
            self.assertEqual(elsewhere.seen, [], "nothing, and no token, went to the redirect's target")

    def test_an_early_answer_is_returned_when_the_upload_is_cut(self):
        # A server refusing the request from its headers (size, token) answers and closes
        # without reading the body; the upload breaks (BrokenPipeError, reset), and the
        # answer is what submit returns.
        problem = b'{"status": 413, "detail": "the upload is larger than this server\'s limit"}'

        def refuse(conn, stop):
            read_head(conn)
            conn.sendall(b"HTTP/1.1 413 Payload Too Large\r\nContent-Type: application/problem+json\r\n"
                         b"Connection: close\r\nContent-Length: %d\r\n\r\n%s" % (len(problem), problem))

        path = upload_file(16 << 20)
        with RawServer(refuse) as server:
            status, location, body = rr.submit(path, server.url, token="s3cret", timeout=10)
        self.assertEqual((status, location), (413, None))
        self.assertEqual(body["status"], 413)

    def test_a_connection_closed_without_an_answer_is_a_connection_error(self):
        path = upload_file(16 << 20)
        with RawServer(read_head) as server:
            with self.assertRaises(ConnectionError) as e:
                rr.submit(path, server.url, token="s3cret", timeout=10)
        self.assertIn("closed the connection before the upload finished", str(e.exception))
        self.assertNotIn("s3cret", str(e.exception))

    def test_the_timeout_is_a_deadline_for_the_whole_call(self):
        def dribble_head(conn, stop):
            # The status line and headers a byte at a time (each byte well within the timeout).
            read_head(conn)
            head = b"HTTP/1.1 202 Accepted\r\nContent-Length: 2\r\n\r\n{}"
            for i in range(len(head)):
                conn.sendall(head[i:i + 1])
                if stop.wait(0.05):
                    return

        def never_read(conn, stop):
            stop.wait(5)

        def dribble_after_head(conn, stop):
            # The status line and headers at once, then the body a byte at a time.
            read_head(conn)
            conn.sendall(b"HTTP/1.1 202 Accepted\r\nContent-Length: 1000\r\n\r\n")
            for _ in range(100):
                conn.sendall(b"x")
                if stop.wait(0.05):
                    return

        small, large = upload_file(), upload_file(32 << 20)
        for name, handler, path in [
            ("body a byte at a time", dribble_after_head, small),
            ("status line a byte at a time", dribble_head, small),
            ("upload never read", never_read, large),
        ]:
            with self.subTest(name):
                with RawServer(handler) as server:
                    start = time.monotonic()
                    with self.assertRaises(TimeoutError) as e:
                        rr.submit(path, server.url, timeout=0.5)
                    took = time.monotonic() - start
                self.assertLess(took, 2.0)
                self.assertIn("timeout=0.5", str(e.exception))

    def test_the_idempotency_key_is_sent_and_checked(self):
        path = upload_file()
        with Server() as server:
            self.assertEqual(rr.submit(path, server.url, idempotency_key="ant-redq-100k-run-1")[0], 202)
            self.assertEqual(rr.submit(path, server.url, idempotency_key="k" * 255)[0], 202)
            self.assertEqual([s["headers"]["Idempotency-Key"] for s in server.seen], ["ant-redq-100k-run-1", "k" * 255])
            for bad in ["", "k" * 256, "run 1", "run-1\n", "r\u00fcn-1", 7]:
                with self.subTest(key=bad):
                    with self.assertRaises(ValueError):
                        rr.submit(path, server.url, idempotency_key=bad)
            self.assertEqual(len(server.seen), 2, "a refused key sends nothing")


if __name__ == "__main__":
    unittest.main()
