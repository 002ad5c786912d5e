"""Spins a small chute up to steady flow and stores its state as the fixture of the
steady-flow test (tests/test_steady_chute.py).

A chute started from rest takes tens to hundreds of tau to reach steady flow, far beyond
a CI test; the test therefore starts from this stored state and checks the physics of
the flow it runs itself. Writes the HDF5 run file (root attrs: scene, params, config,
z_base, spin-up steps; /series of the spin-up; /checkpoint: the final state) and prints
the spin-up series. `--extend` runs a stored file further and appends to it.

The stored fixture: 1,000,000 steps from rest, then `--extend 450000` (jaxdem at git
015835d), 145 tau in all; its <v_x>, sampled every 10 tau, was 0.144 0.531 0.676 0.860 1.049 1.073
1.188 1.159 1.095 1.091 1.118 1.222 1.202 1.259 1.317; per tau it stayed within 1.15-1.34
(mean 1.26) over the last 30 tau.
Its scene and params were then stored with `tangential_damping=False` (gamma_t = 0: the
same law without the dashpot code; the stored run attribute `note` says so).

    python experiments/steady_chute.py [--theta 24 --height 10 --lx 10 --ly 5 --steps 1450000]
    python experiments/steady_chute.py --extend 1000000   # run the stored fixture further
    python experiments/steady_chute.py --check            # the steady-flow test's run: its regime and why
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
    ap.add_argument("--steps", type=int, default=1_450_000, help="spin-up steps from rest")
    ap.add_argument("--sample-every", type=int, default=10_000)
    ap.add_argument("--out", default=FIXTURE)
    ap.add_argument("--extend", type=int, default=0,
                    help="continue the run stored in --out by this many steps instead of a new spin-up")
    ap.add_argument("--check", action="store_true",
                    help="run what tests/test_steady_chute.py runs from --out (30 tau) and print its regime and reason")
    args = ap.parse_args()
    from jaxdem.scenes import chute as CH
    from jaxdem.app import chute_run as CR
    from jaxdem import io
    if args.extend:
        return extend(args.out, args.extend, args.sample_every)
    if args.check:
        return check(args.out)
    config = CH.ChuteConfig(theta=args.theta, height=args.height, lx=args.lx, ly=args.ly, seed=args.seed,
                            polydispersity=args.polydispersity)
    t0 = time.perf_counter()
    chute = CH.build(config)
    meta = dict(job="steady_chute", config=json.dumps(dataclasses.asdict(config)), steps=args.steps,
                sample_every=args.sample_every, z_base=chute.z_base, settle_steps=chute.settle_steps)
    with io.RunFile(args.out, chute.scene, chute.params, meta=meta) as writer:
        res = CR.run_chute(chute, args.steps, sample_every=args.sample_every, progress=True)
        writer.append_series({k: v for k, v in res["series"].items()})
        writer.write_checkpoint(res["state"])
    v = res["series"]["mean_vx"]
    print(f"{config}: {res['n_mobile']} flowing grains, {args.steps} steps in {time.perf_counter() - t0:.0f} s")
    print("<v_x> every 10 samples:", " ".join(f"{x:.3f}" for x in v[::10]))
    print(f"regime {res['regime']}, last-window <v_x> {res['mean_vx']:.4f}, wrote {args.out}")


def extend(path, steps, sample_every):
    """Runs the stored fixture `steps` further; appends the series (time continuing
    the stored series), replaces the checkpoint, adds the steps to the spin-up count."""
    import numpy as np

    from jaxdem import io
    from jaxdem.app import chute_run as CR
    t0 = time.perf_counter()
    chute, stored = CR.load_chute(path)
    meta, t_end = stored["meta"], float(stored["series"]["time"][-1])
    res = CR.run_chute(chute, steps, sample_every=sample_every, progress=True)
    with io.RunFile(path, mode="a", meta=dict(steps=int(meta["steps"]) + steps)) as writer:
        writer.append_series({k: v + t_end if k == "time" else v for k, v in res["series"].items()})
        writer.write_checkpoint(res["state"])
    v = np.concatenate([stored["series"]["mean_vx"], res["series"]["mean_vx"]])
    print(f"{chute.config}: {steps} more steps in {time.perf_counter() - t0:.0f} s, "
          f"{int(meta['steps']) + steps} in all")
    print("<v_x> every 10 samples, whole spin-up:", " ".join(f"{x:.3f}" for x in v[::10]))
    print(f"regime of the extension {res['regime']}, last-window <v_x> {res['mean_vx']:.4f}, wrote {path}")


def check(path):
    """The steady-flow test's run (float64, as the tests): 30 tau from the stored state,
    100 samples, profiles over all of them; prints regime, reason and the stress ratio."""
    import jax
    jax.config.update("jax_enable_x64", True)
    import numpy as np

    from jaxdem.app import chute_run as CR
    chute, _ = CR.load_chute(path)
    res = CR.run_chute(chute, 300_000, sample_every=3000, average_last=1.0)
    print(f"{chute.flow_time:.0f} tau of flow before the run; regime {res['regime']}: {res['regime_reason']}")
    print(f"-sigma_xz/sigma_zz = {res['stress_ratio']:.4f}, tan(theta) = {np.tan(np.deg2rad(chute.config.theta)):.4f}, "
          f"inertia {res['inertia']:.3g}")


if __name__ == "__main__":
    main()
