"""Tests of the recorder: python3 -m unittest discover -s clients/python/tests

Skipped without gymnasium/mcap. The Rust suite (mcap::python_recorder_output_ingests) reads
the files this recorder writes.
"""

import http.server
import json
import os
import re
import sys
import tempfile
import threading
import unittest

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, ".."))
ROOT = os.path.join(HERE, "..", "..", "..")

try:
    import gymnasium as gym
    import numpy as np
    from mcap.reader import make_reader

    import riskcert_recorder as rr
except ImportError as e:  # pragma: no cover
    raise unittest.SkipTest(f"needs gymnasium and mcap: {e}")


def messages(path):
    with open(path, "rb") as f:
        reader = make_reader(f)
        out = [(c.topic, c.message_encoding, s.encoding if s else "", m.data) for s, c, m in reader.iter_messages()]
    with open(path, "rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    return out, meta


class RecorderTest(unittest.TestCase):
    def record(self, encoding, episodes=3, steps=10):
        d = tempfile.mkdtemp()
        path = os.path.join(d, f"p-{encoding}.mcap")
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
        with open(os.path.join(ROOT, "src", "ingest", "mcap", "proto.rs")) as f:
            text = f.read()
        step, episode = re.findall(r'r#"(\{.*?\})"#', text, re.S)[:2]
        self.assertEqual(json.loads(step), rr.STEP_JSON_SCHEMA)
        self.assertEqual(json.loads(episode), rr.EPISODE_JSON_SCHEMA)

    def test_discrete_spaces_are_flattened(self):
        path = os.path.join(tempfile.mkdtemp(), "f.mcap")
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

    def test_a_terminal_step_at_the_time_limit_is_recorded_as_terminated(self):
        # Gymnasium lets a step return terminated and truncated both true (CartPole's pole
        # falling on its 500th step); riskcert's convention has one reason per end, and a
        # terminal state wins: its value is 0 whatever the time limit.
        class FallsAtThree(gym.Env):
            observation_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
            action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

            def reset(self, *, seed=None, options=None):
                super().reset(seed=seed)
                self.t = 0
                return np.zeros(1, np.float32), {}

            def step(self, action):
                self.t += 1
                return np.zeros(1, np.float32), 1.0, self.t == 3, False, {}

        path = os.path.join(tempfile.mkdtemp(), "both.mcap")
        inner = gym.wrappers.TimeLimit(FallsAtThree(), max_episode_steps=3)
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
        msgs, _ = messages(path)
        steps = [json.loads(d) for t, _, _, d in msgs if t == rr.STEP_TOPIC]
        ends = [json.loads(d) for t, _, _, d in msgs if t == rr.EPISODE_TOPIC]
        self.assertEqual((steps[-1]["terminated"], steps[-1]["truncated"]), (True, False))
        self.assertEqual((ends[0]["terminated"], ends[0]["truncated"]), (True, False))

    def test_non_finite_values_are_refused(self):
        w = rr.RolloutWriter(os.path.join(tempfile.mkdtemp(), "x.mcap"))
        with self.assertRaises(ValueError):
            w.write_step(0, 0, [float("nan")], [], 0.0, False, False)
        w.finish()

    def test_metadata_is_checked_when_given_and_read_back_as_given(self):
        path = os.path.join(tempfile.mkdtemp(), "m.mcap")
        # JSON cannot hold these: refused when given, not when the file is finished (which
        # used to lose the whole recording).
        for bad in [float("nan"), {1, 2}, object()]:
            with self.assertRaises(ValueError):
                rr.RolloutWriter(path, metadata={"discount": bad})
        w = rr.RolloutWriter(path, metadata={"discount": np.float32(0.5), "return_range": np.array([0, 10])})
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

    def test_ids_and_seeds_outside_their_integer_types_are_refused(self):
        for encoding in ["json", "protobuf"]:
            w = rr.RolloutWriter(os.path.join(tempfile.mkdtemp(), "s.mcap"), encoding=encoding)
            for bad in [2**64, -1, 1.5, True]:
                with self.assertRaises(ValueError):
                    w.write_step(bad, 0, [1.0], [0.0], 1.0, False, False)
            with self.assertRaises(ValueError):
                w.write_episode(0, 1, True, False, seed=2**63)
            with self.assertRaises(ValueError):
                w.write_episode(0, 1, True, False, seed=-(2**63) - 1)
            w.write_episode(0, 1, True, False, seed=-(2**63))
            w.finish()
        env = rr.RecordRollouts(gym.make("CartPole-v1"), os.path.join(tempfile.mkdtemp(), "c.mcap"))
        with self.assertRaises(ValueError):
            env.reset(seed=2**64 + 3)
        env.close()

    def test_submit_posts_the_file(self):
        seen = {}

        class Handler(http.server.BaseHTTPRequestHandler):
            def do_POST(self):
                seen["path"] = self.path
                seen["headers"] = dict(self.headers)
                seen["body"] = self.rfile.read(int(self.headers["Content-Length"]))
                body = json.dumps({"id": "j1", "status": "queued"}).encode()
                self.send_response(202)
                self.send_header("Location", "/jobs/j1")
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

            def log_message(self, *args):
                pass

        server = http.server.HTTPServer(("127.0.0.1", 0), Handler)
        threading.Thread(target=server.serve_forever, daemon=True).start()
        try:
            path = self.record("json", episodes=1, steps=2)
            url = f"http://127.0.0.1:{server.server_port}"
            status, location, body = rr.submit(path, url, preset="paper", params={"loss.clip": 500000}, token="t0k")
        finally:
            server.shutdown()
            server.server_close()
        self.assertEqual((status, location, body), (202, "/jobs/j1", {"id": "j1", "status": "queued"}))
        self.assertEqual(seen["path"], "/jobs?preset=paper&loss.clip=500000")
        self.assertEqual(seen["headers"]["Content-Type"], "application/x-mcap")
        self.assertEqual(seen["headers"]["Authorization"], "Bearer t0k")
        with open(path, "rb") as f:
            self.assertEqual(seen["body"], f.read())


if __name__ == "__main__":
    unittest.main()
