#!/usr/bin/env python3
"""Rebuild the shipped example validation file from the Ant fixture.

    python3 examples/excerpt.py ../shared/fixtures/ant-redq-100k/validation.jsonl.gz \
        examples/ant-redq-100k-validation.jsonl.gz

It keeps the fixture's first EPISODES episodes unchanged except that observations and
actions are rounded to 4 significant digits (relative error <= 5e-4, about float16's), which
is what lets 56 episodes fit under the repository's 5 MiB file limit; rewards, `terminated`,
`truncated` and the episode numbers are exact. The metadata line is what a recorder writes:
`max_episode_steps` (the env's time limit, hence the time feature) and a `return_range`
declared for Ant-v4 before any rollout (the policy statements need it).
"""
import gzip
import json
import sys

EPISODES = 56
DIGITS = 4
METADATA = {
    "env_id": "Ant-v4",
    "policy_id": "redq-ant-100k-seed01",
    "algorithm": "REDQ",
    "max_episode_steps": 1000,
    "discount": 0.99,
    "source": "the first 56 episodes of ../shared/fixtures/ant-redq-100k "
    "(Bahar-Tasdighi/recursive_PAC_Bayes_RL @ f8ba8b3, MIT); observations and actions "
    "rounded to 4 significant digits, rewards exact (examples/excerpt.py)",
    "split": "validation",
    "return_range": [-1000, 7000],
}


def rounded(xs):
    return [float("%.*g" % (DIGITS, x)) for x in xs]


def main(src, dst):
    with gzip.open(src, "rt") as f, gzip.open(dst, "wt", compresslevel=9) as out:
        out.write(json.dumps({"metadata": METADATA}) + "\n")
        for i, line in enumerate(f):
            if i == EPISODES:
                break
            ep = json.loads(line)
            ep["observations"] = [rounded(o) for o in ep["observations"]]
            ep["actions"] = [rounded(a) for a in ep["actions"]]
            if ep.get("final_observation") is not None:
                ep["final_observation"] = rounded(ep["final_observation"])
            out.write(json.dumps(ep, separators=(",", ":")) + "\n")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
