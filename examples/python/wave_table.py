#!/usr/bin/env python3
"""Writes a wave table for `pas-cli wave --table FILE`: one period of a staircase with rounded
risers (a shape the built-in sine, triangle and square are not), as a CSV of positions in µm,
one point per line under a header.

    python3 examples/python/wave_table.py points.csv [--points 200] [--centre-um 9] [--steps 4]

Played with `pas-cli wave --y table --table points.csv --rate 1000 --cycles 3`: 200 points
at 1000 points/s is a period of 0.2 s. Standard library only.
"""
import argparse
import math


def staircase(points: int, centre_um: float, steps: int, step_um: float) -> list:
    """Up `steps` steps of `step_um` and down again, each riser a raised cosine."""
    out = []
    for k in range(points):
        u = k / points  # phase in [0, 1)
        level = 2 * steps * u if u < 0.5 else 2 * steps * (1 - u)  # 0 .. steps .. 0
        whole = math.floor(level)
        frac = level - whole
        # Each unit of level: flat for half of it, a raised-cosine riser for the other half.
        riser = 0.0 if frac < 0.5 else 0.5 * (1 - math.cos(2 * math.pi * (frac - 0.5)))
        out.append(centre_um + step_um * (whole + riser - steps / 2))
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("path")
    p.add_argument("--points", type=int, default=200)
    p.add_argument("--centre-um", type=float, default=9.0)
    p.add_argument("--steps", type=int, default=4)
    p.add_argument("--step-um", type=float, default=1.0)
    a = p.parse_args()
    pts = staircase(a.points, a.centre_um, a.steps, a.step_um)
    with open(a.path, "w", encoding="utf-8") as f:
        f.write("y_um\n")
        for v in pts:
            f.write(f"{v:.6f}\n")
    print(f"wrote {a.path}: {len(pts)} points in [{min(pts):.3f}, {max(pts):.3f}] µm")


if __name__ == "__main__":
    main()
