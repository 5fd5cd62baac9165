"""Make the deterministic 24-hour PV and load profiles at 1-minute resolution.

Writes ``config/profiles_1min.csv`` with 1440 rows: ``minute`` (0..1439, minute of day),
``pv_fraction`` (PV output as a fraction of rated power) and ``load_fraction`` (feeder load
as a fraction of peak). Shapes follow the paper's Figures 2 and 6:

- PV: a clear-sky bell between 06:00 and 18:00 peaking at 1.0 at 12:00, with passing-cloud
  dips (deterministic, seeded) between 09:30 and 15:30; the 12:00 minute itself is clear so the
  static case (12:00) sees full PV;
- load: a residential/commercial day, 0.45 at night, a morning rise, 0.80 around noon and the
  1.00 peak near 19:00.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

MINUTES = 1440
SEED = 37


def pv_profile(rng: np.random.Generator) -> np.ndarray:
    """PV output per minute as a fraction of rating."""
    hour = np.arange(MINUTES) / 60.0
    daylight = np.clip((hour - 6.0) / 12.0, 0.0, 1.0)
    clear = np.sin(np.pi * daylight) ** 1.5
    dips = np.ones(MINUTES)
    for _ in range(9):
        centre = rng.uniform(9.5, 15.5) * 60.0
        width = rng.uniform(4.0, 15.0)
        depth = rng.uniform(0.15, 0.45)
        minute = np.arange(MINUTES)
        dips -= depth * np.exp(-0.5 * ((minute - centre) / width) ** 2)
    dips[11 * 60 + 45 : 12 * 60 + 16] = 1.0  # the static case's 12:00 is clear sky
    return np.clip(clear * np.clip(dips, 0.3, 1.0), 0.0, 1.0)


def load_profile() -> np.ndarray:
    """Feeder load per minute as a fraction of peak (smooth, two humps, evening peak)."""
    hour = np.arange(MINUTES) / 60.0
    base = 0.45
    morning = 0.30 * np.exp(-0.5 * ((hour - 9.0) / 2.2) ** 2)
    midday = 0.28 * np.exp(-0.5 * ((hour - 12.5) / 2.5) ** 2)
    evening = 0.52 * np.exp(-0.5 * ((hour - 19.0) / 1.8) ** 2)
    shape = base + morning + midday + evening
    noon = 12 * 60
    shape /= shape.max()  # peak 1.0, then pin noon at 0.80 by a smooth tilt around noon
    tilt = 0.80 / shape[noon]
    weight = np.exp(-0.5 * ((hour - 12.0) / 3.0) ** 2)
    shape *= 1.0 + (tilt - 1.0) * weight
    return shape / shape.max() if shape.max() > 1.0 else shape


def main() -> None:
    here = Path(__file__).resolve().parents[1]
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=here / "profiles_1min.csv")
    args = parser.parse_args()
    rng = np.random.default_rng(SEED)
    pv = pv_profile(rng)
    load = load_profile()
    with open(args.out, "w") as f:
        f.write("minute,pv_fraction,load_fraction\n")
        for minute in range(MINUTES):
            f.write(f"{minute},{pv[minute]:.6f},{load[minute]:.6f}\n")
    print(f"wrote {args.out}: pv peak {pv.max():.3f} at minute {pv.argmax()}, "
          f"load at 12:00 {load[720]:.3f}, load peak at minute {load.argmax()}")


if __name__ == "__main__":
    main()
