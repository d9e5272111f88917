#!/usr/bin/env python3
"""Reference values for riskcert's bounds, computed independently of the Rust code.

Writes tests/vectors/policy-bounds.json (next to this script). Pure Python 3 standard
library: exact integer arithmetic for Maurer's xi(n), bisection for the kl inverses, and
direct transcriptions of the published constructions for the mean bounds. Run:

    python3 tests/vectors/policy_bounds.py [path/to/shared/vectors/bounds.json]

Sections
- "xi_cases": the PAC-Bayes-kl / split-kl / recursive cases of the shared v0.1 vector file
  (../shared/vectors/bounds.json, whose numbers used ln(2 sqrt(n)/delta)), recomputed with
  ln(xi(n)/delta). Their inputs are copied, so the JSON does not need the shared file.
- "mean_cases": Anderson's lower/upper bound, the one-sided hedged-capital betting
  lower/upper bound (Waudby-Smith & Ramdas 2024, predictable plug-in bets, Ville's
  inequality on the running maximum of the capital) and the exact Clopper-Pearson lower
  bound, on seeded synthetic samples and on the Ant fixture's returns normalized by [0, 8000]
  (when ../shared/fixtures is present).
"""
import json
import math
import os
import sys
from fractions import Fraction

HERE = os.path.dirname(os.path.abspath(__file__))

# ---------------------------------------------------------------------------------------
# kl and its inverses
# ---------------------------------------------------------------------------------------


def kl(q, p):
    """Binary relative entropy kl(q || p), 0 ln 0 = 0."""
    out = 0.0
    if q > 0:
        if p == 0:
            return math.inf
        out += q * math.log(q / p)
    if q < 1:
        if p == 1:
            return math.inf
        out += (1 - q) * math.log((1 - q) / (1 - p))
    return out


def kl_inv_upper(q, eps):
    """max{p in [q, 1] : kl(q||p) <= eps}, by bisection to the last bit."""
    if eps == 0 or q == 1:
        return q
    if kl(q, 1.0) <= eps:
        return 1.0
    lo, hi = q, 1.0
    for _ in range(3000):
        mid = (lo + hi) / 2
        if mid in (lo, hi):
            break
        if kl(q, mid) <= eps:
            lo = mid
        else:
            hi = mid
    return lo


# ---------------------------------------------------------------------------------------
# Maurer's xi(n), exactly
# ---------------------------------------------------------------------------------------

_XI = {}


def xi(n):
    """xi(n) = sum_k C(n,k) (k/n)^k (1-k/n)^(n-k) = n^-n sum_k C(n,k) k^k (n-k)^(n-k),
    summed in exact integers and rounded once (0^0 = 1)."""
    if n not in _XI:
        s, c = 0, 1
        for k in range(n + 1):
            if k > 0:
                c = c * (n - k + 1) // k
            s += c * pow(k, k) * pow(n - k, n - k)
        _XI[n] = float(Fraction(s, n**n))
    return _XI[n]


def pac_bayes_kl_xi(emp, kl_div, n, delta):
    return kl_inv_upper(emp, (kl_div + math.log(xi(n) / delta)) / n)


def split_kl_excess_xi(components, gamma, kl_div, n, delta):
    """Edges (-gamma, 0, 1): -gamma + gamma*u_1 + 1*u_2, each u_j = kl_inv_upper at delta/2."""
    eps = (kl_div + math.log(2 * xi(n) / delta)) / n
    u = [kl_inv_upper(c, eps) for c in components]
    return -gamma + gamma * u[0] + 1.0 * u[1]


def recursive_xi(stages, gamma, delta):
    d = delta / len(stages)
    out = []
    for s in stages:
        if "emp" in s:
            b = pac_bayes_kl_xi(s["emp"], s["kl"], s["n"], d)
        else:
            b = split_kl_excess_xi(s["components"], gamma, s["kl"], s["n"], d) + gamma * out[-1]
        out.append(b)
    return out


def xi_cases(shared_path):
    with open(shared_path) as f:
        doc = json.load(f)
    out = []
    for c in doc["cases"]:
        fn = c["fn"]
        if fn == "pac_bayes_kl":
            e = pac_bayes_kl_xi(c["emp"], c["kl"], c["n"], c["delta"])
            out.append({k: c[k] for k in ("fn", "emp", "kl", "n", "delta")} | {"expected": e, "v1_expected": c["expected"]})
        elif fn == "split_kl_excess":
            e = split_kl_excess_xi(c["components"], c["gamma"], c["kl"], c["n"], c["delta"])
            out.append({k: c[k] for k in ("fn", "gamma", "components", "kl", "n", "delta")} | {"expected": e, "v1_expected": c["expected"]})
        elif fn == "recursive":
            e = recursive_xi(c["stages"], c["gamma"], c["delta"])
            out.append({k: c[k] for k in ("fn", "gamma", "delta", "stages")} | {"expected": e, "v1_expected": c["expected"]})
    return out


# ---------------------------------------------------------------------------------------
# Mean bounds of one sample in [0, 1]
# ---------------------------------------------------------------------------------------


def anderson_lower(xs, delta):
    """Move mass eps = sqrt(ln(1/delta)/(2n)) from the largest values to 0, take the mean."""
    n = len(xs)
    eps = math.sqrt(math.log(1 / delta) / (2 * n))
    ys = sorted(xs)
    keep = 1 - min(eps, 1.0)  # mass kept, from the bottom up
    total, used = 0.0, 0.0
    for y in ys:
        m = min(1 / n, max(0.0, keep - used))
        total += m * y
        used += 1 / n
    return total


def anderson_upper(xs, delta):
    """Move mass eps from the smallest values to 1, take the mean."""
    n = len(xs)
    eps = math.sqrt(math.log(1 / delta) / (2 * n))
    ys = sorted(xs, reverse=True)
    keep = 1 - min(eps, 1.0)
    total, used = min(eps, 1.0) * 1.0, 0.0
    for y in ys:
        m = min(1 / n, max(0.0, keep - used))
        total += m * y
        used += 1 / n
    return total


C_TRUNC = 0.75


def betting_lower(xs, delta):
    """inf of {m : max_t prod_{i<=t} (1 + lam_i(m)(x_i - m)) < 1/delta}, with
    lam_i(m) = min(sqrt(2 ln(1/delta) / (n s2_{i-1})), C_TRUNC/m),
    mu_t = (1/2 + sum_{i<=t} x_i)/(t+1), s2_t = (1/4 + sum_{i<=t} (x_i - mu_i)^2)/(t+1).
    The capital is non-increasing in m: bisection, returning the rejected side."""
    n = len(xs)
    lam_dot = []
    s2, sx, ssq = 0.25, 0.0, 0.0
    for t, x in enumerate(xs, start=1):
        lam_dot.append(math.sqrt(2 * math.log(1 / delta) / (n * s2)))
        sx += x
        mu_t = (0.5 + sx) / (t + 1)
        ssq += (x - mu_t) ** 2
        s2 = (0.25 + ssq) / (t + 1)
    thr = math.log(1 / delta)

    def rejected(m):
        cap = C_TRUNC / m if m > 0 else math.inf
        logk, best = 0.0, 0.0
        for x, l in zip(xs, lam_dot):
            logk += math.log1p(min(l, cap) * (x - m))
            best = max(best, logk)
        return best >= thr

    if not rejected(0.0):
        return 0.0
    lo, hi = 0.0, 1.0
    while True:
        mid = (lo + hi) / 2
        if mid in (lo, hi):
            return lo
        if rejected(mid):
            lo = mid
        else:
            hi = mid


def betting_upper(xs, delta):
    return 1 - betting_lower([1 - x for x in xs], delta)


def binom_sf(k, n, p):
    """P(Bin(n, p) >= k), summed exactly in floats from the log pmf."""
    if k <= 0:
        return 1.0
    terms = []
    for i in range(k, n + 1):
        if p == 0:
            terms.append(0.0)
            continue
        if p == 1:
            terms.append(1.0 if i == n else 0.0)
            continue
        lp = math.lgamma(n + 1) - math.lgamma(i + 1) - math.lgamma(n - i + 1) + i * math.log(p) + (n - i) * math.log1p(-p)
        terms.append(math.exp(lp))
    return math.fsum(terms)


def clopper_pearson_lower(k, n, delta):
    """The p with P(Bin(n, p) >= k) = delta (0 when k = 0); bisection."""
    if k == 0:
        return 0.0
    lo, hi = 0.0, k / n
    for _ in range(200):
        mid = (lo + hi) / 2
        if mid in (lo, hi):
            break
        if binom_sf(k, n, mid) < delta:
            lo = mid
        else:
            hi = mid
    return lo


def samples():
    """Seeded synthetic samples in [0, 1] (Python's Mersenne Twister; values are stored)."""
    import random

    rng = random.Random(20261215)
    out = []
    out.append(("uniform_30", [rng.random() for _ in range(30)]))
    out.append(("beta_2_5_100", [rng.betavariate(2, 5) for _ in range(100)]))
    out.append(("narrow_200", [min(1.0, max(0.0, rng.gauss(0.55, 0.05))) for _ in range(200)]))
    out.append(("bernoulli_0.2_50", [float(rng.random() < 0.2) for _ in range(50)]))
    out.append(("single", [0.7]))
    return out


def ant_samples(fixture_dir):
    import gzip

    out = []
    for split in ("validation", "test"):
        path = os.path.join(fixture_dir, split + ".jsonl.gz")
        if not os.path.exists(path):
            return []
        rs = []
        with gzip.open(path, "rt") as f:
            for line in f:
                rs.append(math.fsum(json.loads(line)["rewards"]))
        out.append((f"ant_{split}_0_8000", [(r - 0.0) / 8000.0 for r in rs]))
    return out


def mean_cases(fixture_dir):
    cases = []
    for name, xs in samples() + ant_samples(fixture_dir):
        for delta in (0.025, 0.1):
            row = {"name": name, "x": xs, "delta": delta}
            row["mean_lower_anderson"] = anderson_lower(xs, delta)
            row["mean_upper_anderson"] = anderson_upper(xs, delta)
            row["mean_lower_betting"] = betting_lower(xs, delta)
            row["mean_upper_betting"] = betting_upper(xs, delta)
            cases.append(row)
    cp = []
    for k, n, delta in ((0, 10, 0.05), (1, 10, 0.05), (7, 40, 0.025), (30, 100, 0.0125), (25, 100, 0.0125), (50, 50, 0.1)):
        cp.append({"k": k, "n": n, "delta": delta, "expected": clopper_pearson_lower(k, n, delta)})
    return cases, cp


def main():
    shared = sys.argv[1] if len(sys.argv) > 1 else os.path.join(HERE, "..", "..", "..", "shared", "vectors", "bounds.json")
    doc = {
        "about": "riskcert reference values (float64) computed by tests/vectors/policy_bounds.py, "
        "independently of the Rust code; compare with relative tolerance 1e-9 (absolute 1e-12). "
        "xi_cases: the v0.1 PAC-Bayes cases of shared/vectors/bounds.json recomputed with ln(xi(n)/delta) "
        "(v1_expected: the old ln(2 sqrt(n)/delta) value, never smaller). "
        "mean_cases: samples x in [0,1] with delta and the expected mean_lower/upper_anderson and "
        "mean_lower/upper_betting; clopper_pearson_lower_cases: exact binomial lower bounds.",
        "xi_cases": xi_cases(shared),
    }
    fixture = os.path.join(os.path.dirname(shared), "..", "fixtures", "ant-redq-100k")
    doc["mean_cases"], doc["clopper_pearson_lower_cases"] = mean_cases(fixture)
    path = os.path.join(HERE, "policy-bounds.json")
    with open(path, "w") as f:
        json.dump(doc, f, indent=1)
        f.write("\n")
    print("wrote", path)


if __name__ == "__main__":
    main()
