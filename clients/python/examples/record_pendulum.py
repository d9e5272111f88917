"""Records 3 short Pendulum-v1 episodes with a fixed policy, as json+zstd and protobuf+zstd MCAP.

    python3 record_pendulum.py OUT_DIR [EPISODES] [STEPS]

Writes OUT_DIR/pendulum-json.mcap and OUT_DIR/pendulum-protobuf.mcap (the same episodes).
Exits 77 when gymnasium or mcap is not installed (the Rust test then skips).
"""

import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

try:
    import gymnasium as gym
    import numpy as np

    from riskcert_recorder import RecordRollouts
except ImportError as e:  # pragma: no cover
    print(f"skip: {e}", file=sys.stderr)
    sys.exit(77)


def record(path: str, encoding: str, episodes: int, steps: int) -> None:
    # The least reward per step is -(pi^2 + 0.1 * 8^2 + 0.001 * 2^2) = -16.2736044.
    with RecordRollouts(
        gym.make("Pendulum-v1", max_episode_steps=steps),
        path,
        encoding=encoding,
        compression="zstd",
        policy_id="sine-policy",
        discount=0.99,
        return_range=[-16.2736044 * steps, 0],
    ) as env:
        for episode in range(episodes):
            obs, _ = env.reset(seed=100 + episode)
            t, done = 0, False
            while not done:
                action = np.array([2.0 * np.sin(0.3 * t + episode)], dtype=np.float32)
                obs, reward, terminated, truncated, _ = env.step(action)
                done = terminated or truncated
                t += 1


def main() -> None:
    out = sys.argv[1]
    episodes = int(sys.argv[2]) if len(sys.argv) > 2 else 3
    steps = int(sys.argv[3]) if len(sys.argv) > 3 else 20
    os.makedirs(out, exist_ok=True)
    for encoding in ("json", "protobuf"):
        record(os.path.join(out, f"pendulum-{encoding}.mcap"), encoding, episodes, steps)


if __name__ == "__main__":
    main()
