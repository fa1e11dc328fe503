"""`python -m tokensteer_plugin_neural_replay OUT.npz|OUT.csv [--seed N] [--reaches N]`: write a generated recording."""

from __future__ import annotations

import argparse

import numpy as np

from .generate import GeneratorSettings, generate
from .recording import save


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("out", help="output file, .npz or .csv")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--reaches", type=int, default=12)
    parser.add_argument("--rest-s", type=float, default=None, help="total rest time at least this long")
    parser.add_argument("--dims", type=int, choices=(2, 3), default=3)
    args = parser.parse_args(argv)
    rec = generate(GeneratorSettings(seed=args.seed), n_reaches=args.reaches, rest_s_total=args.rest_s, dims=args.dims)
    save(rec, args.out)
    active = float(np.mean(rec.labels != "rest"))
    print(f"wrote {args.out}: {len(rec.t)} bins, {rec.duration_s:.1f} s at {rec.sample_rate_hz:.0f} Hz, {active:.0%} reaching")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
