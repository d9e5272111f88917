"""Records the shipped CartPole example: a linear policy that fails about half the time.

    python3 record_cartpole.py OUT_DIR

Writes OUT_DIR/cartpole-linear-validation.mcap (reset seeds 0..159) and
OUT_DIR/cartpole-linear-test.mcap (seeds 10000..10099), protobuf + zstd. The policy pushes
right when w·obs > 0 with w = (-0.08, 0, 1, 0.3) (cart position, velocity, pole angle, angular
velocity): it balances the pole but lets the cart drift, so about half the episodes end by
falling (terminated) before the 500-step limit. The declared return_range, [0, 500], comes
from the environment alone (reward 1 per step, at most 500 steps).

A value-risk clip declared from the same facts: the discounted return-to-go lies in
[0, (1 - 0.99^500) / 0.01] = [0, 99.343], so no squared error exceeds 99.343^2 = 9869.0221:

    riskcert certify OUT_DIR/cartpole-linear-validation.mcap \
        --test OUT_DIR/cartpole-linear-test.mcap --set loss.clip=9869.0221

Exits 77 when gymnasium or mcap is not installed.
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

W = np.array([-0.08, 0.0, 1.0, 0.3])
SPLITS = (("validation", range(160)), ("test", range(10000, 10100)))


def main() -> None:
    out = sys.argv[1]
    os.makedirs(out, exist_ok=True)
    for split, seeds in SPLITS:
        with RecordRollouts(
            gym.make("CartPole-v1"),
            os.path.join(out, f"cartpole-linear-{split}.mcap"),
            encoding="protobuf",
            compression="zstd",
            policy_id="cartpole-linear-w-0.08-0-1-0.3",
            discount=0.99,
            return_range=[0, 500],
            split=split,
        ) as env:
            for seed in seeds:
                obs, _ = env.reset(seed=seed)
                done = False
                while not done:
                    obs, _, terminated, truncated, _ = env.step(int(float(W @ obs) > 0.0))
                    done = terminated or truncated


if __name__ == "__main__":
    main()
