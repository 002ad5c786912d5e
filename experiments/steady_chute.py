"""Spins a small chute up to steady flow and stores its state as the fixture of the
steady-flow test (tests/test_steady_chute.py).

A chute started from rest takes tens of tau to reach steady flow (measured with LAMMPS on
this pile, 300 tau at theta = 24: <v_x> levels off at ~1.35 d/tau after ~50 tau), far
beyond a CI test;
the test therefore starts from this stored steady state and checks the physics of the
flow it runs itself. Writes the HDF5 run file (root attrs: scene, params, config, z_base,
spin-up steps; /series of the spin-up; /checkpoint: the final state) and prints the
spin-up series.

    python experiments/steady_chute.py [--theta 24 --height 10 --lx 10 --ly 5 --steps 1000000]
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time

HERE = os.path.dirname(os.path.abspath(__file__))
FIXTURE = os.path.join(HERE, "..", "tests", "data", "steady_chute.h5")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--theta", type=float, default=24.0)
    ap.add_argument("--height", type=float, default=10.0)
    ap.add_argument("--lx", type=float, default=10.0)
    ap.add_argument("--ly", type=float, default=5.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--polydispersity", type=float, default=0.0, help="diameters uniform in [1-p, 1+p]")
    ap.add_argument("--steps", type=int, default=1_000_000, help="spin-up steps from rest")
    ap.add_argument("--sample-every", type=int, default=10_000)
    ap.add_argument("--out", default=FIXTURE)
    args = ap.parse_args()
    from jaxdem import chute as CH
    from jaxdem import io
    config = CH.ChuteConfig(theta=args.theta, height=args.height, lx=args.lx, ly=args.ly, seed=args.seed,
                            polydispersity=args.polydispersity)
    t0 = time.perf_counter()
    chute = CH.build(config)
    meta = dict(job="steady_chute", config=json.dumps(dataclasses.asdict(config)), steps=args.steps,
                sample_every=args.sample_every, z_base=chute.z_base, settle_steps=chute.settle_steps)
    with io.RunFile(args.out, chute.scene, chute.params, meta=meta) as writer:
        res = CH.run_chute(chute, args.steps, sample_every=args.sample_every, progress=True)
        writer.append_series({k: v for k, v in res["series"].items()})
        writer.write_checkpoint(res["state"])
    v = res["series"]["mean_vx"]
    print(f"{config}: {res['n_mobile']} flowing grains, {args.steps} steps in {time.perf_counter() - t0:.0f} s")
    print("<v_x> every 10 samples:", " ".join(f"{x:.3f}" for x in v[::10]))
    print(f"regime {res['regime']}, last-window <v_x> {res['mean_vx']:.4f}, wrote {args.out}")


if __name__ == "__main__":
    main()
