"""Throughput of a jaxdem time step (particle-steps per second), with LAMMPS alongside.

System (every case): N unit spheres (d = 1, m = 1) in an x,y-periodic slab filled to
H = 20 d above a PlaneWall floor at z = 0 (normal (0, 0, 1)), gravity (0, 0, -1),
Hookean contacts with the reference grain of `jaxdem.make_params` (k_n = 2e5,
gamma_n = 50, k_t = 2/7 k_n, gamma_t = 0, mu = 0.5, dt = 1e-4), skin 0.1, default
integrator, Scene(monodisperse=True, frozen_grains=False) (what this system is: one grain
size, no frozen grains; --general for the general scene, which gathers each partner's
radius and mass). Configuration (bench_config.py, cached under experiments/results/cache/):
a random FIRE-relaxed pack at phi = 0.58, then settled under gravity for 15,000 steps
with LAMMPS gran/hooke/history when `lmp` exists (a loaded pile, as in a real run;
tangential history is not carried over); without LAMMPS the unsettled pack is used.

Cases: N in --sizes; "frictionless" (Scene(friction=False)), "history" (friction=True,
rotation=True, tangential_damping=False: gamma_t = 0 compiled out, as in a chute built
with the reference grain) and "history+dashpot" (the same with the tangential dashpot
code, evaluated with gamma_t = 0: the same physics); float32 and float64, each dtype in its
own subprocess of this script (x64 enabled at process start only for float64).

Per case: each chunk is one `jaxdem.run(..., n_steps=chunk, chunk=chunk)` call. The
first (trace + compile + one chunk) is timed on its own, then the planned chunks
(FULL_PLAN / QUICK_PLAN) with block_until_ready; a call that reallocated its neighbour
list (and so compiled again and re-ran its chunk) is not a time of the step: its time is
dropped and one more chunk is timed. Throughput = (steps x N) / seconds over the quiet
timed chunks; compile = trace + lowering + XLA compile from jax.monitoring. The timed
chunks observe nothing. Neighbour rebuilds are counted afterwards in an untimed replay
of the same chunks from the same start (the run is deterministic, so it rebuilds on the
same steps), through a cheap observable taken every OBSERVE_EVERY steps (sum of the
reference positions of <= 64 sampled grains, which changes when the list was rebuilt;
two rebuilds within OBSERVE_EVERY steps would count as one; observing inside the timed
chunks would slow them).

The machine may be shared: before each case the script waits (bounded) for other
processes to go quiet and records how many cores they kept busy while it measured
(column "other load").

LAMMPS (when `lmp` is on PATH; bench_lammps.py): the same positions and velocities as a
data file, 1 MPI rank, OMP_NUM_THREADS=1, the same number of steps as jaxdem's first +
timed chunks, atom-steps/s from its "Loop time" line. LAMMPS is double precision.

Usage:
  python experiments/bench_step.py              # full run (the first time also FIRE + LAMMPS settling, cached)
  python experiments/bench_step.py --quick      # smoke test (N = 2000, 10000; short chunks)
  python experiments/bench_step.py --sizes 2000 10000 --dtypes float32
Writes experiments/results/bench_step.md (+ .json with every number); --out to change
(ab_step.py passes it, also to older revisions of this script).
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from harness import (CACHE, QUIET, LoadMeter, QuietWait, library_note, machine_info, machine_lines,  # noqa: E402
                     results_path, table, wait_for_quiet, write_json, write_text)

PHI = 0.58
HEIGHT = 20.0
HEADROOM = 2.0      # scene box z = H + headroom (cell-list extent only; z is not periodic)
SETTLE_STEPS = 15000
MODELS = ("frictionless", "history", "history+dashpot")
# the LAMMPS run each model is compared with (LAMMPS always evaluates the tangential dashpot)
LAMMPS_MODEL = {"frictionless": "frictionless", "history": "history", "history+dashpot": "history"}
OBSERVE_EVERY = 10  # steps between rebuild observations (chunks are multiples)

# (steps per chunk, timed chunks) per N
FULL_PLAN = {2000: (1000, 3), 10000: (500, 3), 50000: (200, 2)}
QUICK_PLAN = {2000: (200, 2), 10000: (100, 2), 50000: (50, 2)}


def plan_for(n, quick):
    plan = QUICK_PLAN if quick else FULL_PLAN
    if n in plan:
        return plan[n]
    target = 2e6 if quick else 1e7  # particle-steps per chunk for other sizes
    return max(20, int(round(target / n / 10)) * 10), 2 if quick else 3


# ----------------------------------------------------------------------------- jaxdem (child)


def run_chunk(scene, params, state, chunk, observe=None):
    """One chunk with `jaxdem.run`: (state, observations, wall seconds, regrowths).
    A call that regrew its list ran the chunk twice and compiled again."""
    import jax

    import jaxdem
    t = time.perf_counter()
    new, obs, regrowths = jaxdem.run(scene, params, state, chunk, chunk=chunk, observe=observe,
                                     observe_every=OBSERVE_EVERY if observe else 1)
    jax.block_until_ready((new, obs))
    return new, obs, time.perf_counter() - t, regrowths


def child_main(args):
    if args.dtype == "float64":
        import jax
        jax.config.update("jax_enable_x64", True)
    import jax
    import jax.numpy as jnp
    import numpy as np

    import jaxdem

    dtype = jnp.float64 if args.dtype == "float64" else jnp.float32
    waits = QuietWait(args.max_wait, args.max_wait_case)
    compile_events = []
    compile_names = ("/jax/core/compile/jaxpr_trace_duration", "/jax/core/compile/jaxpr_to_mlir_module_duration",
                     "/jax/core/compile/backend_compile_duration")
    jax.monitoring.register_event_duration_secs_listener(
        lambda name, dur, **kw: compile_events.append(dur) if name in compile_names else None)
    results = []
    for cfg_path in args.configs:
        z = np.load(cfg_path)
        pos, vel, omega = z["position"], z["velocity"], z["angular_velocity"]
        lx, ly, h = (float(b) for b in z["box"])
        n = pos.shape[0]
        chunk, n_chunks = plan_for(n, args.quick)
        stride = max(1, n // 64)

        def observe(s, stride=stride):
            return jnp.sum(s.neighbor.reference_position[::stride])

        for model in args.models:
            hist = model != "frictionless"
            scene = jaxdem.Scene(box=(lx, ly, h + HEADROOM), boundary="periodic_xy", friction=hist,
                                 rotation=hist, tangential_damping=model == "history+dashpot",
                                 walls=(jaxdem.PlaneWall((0.0, 0.0, 1.0)),), monodisperse=args.monodisperse,
                                 frozen_grains=not args.monodisperse)
            params = jaxdem.make_params(scene, dtype=dtype)
            t0 = time.perf_counter()
            state = jaxdem.init_state(scene, params, pos, 0.5, velocity=vel,
                                      angular_velocity=omega if hist else None, dtype=dtype)
            jax.block_until_ready(state)
            t_init = time.perf_counter() - t0
            k_slots = int(state.neighbor.idx.shape[1])

            start = state
            compile_events.clear()
            state, _, t_first, regrowths = run_chunk(scene, params, state, chunk)
            t_compile = float(sum(compile_events))
            times, loads = [], []
            n_run, extra = 1, 0  # chunks run (first + timed + regrown), extra timed chunks
            while True:
                quiet = waits.wait()
                meter = LoadMeter()
                state, _, dt, grown = run_chunk(scene, params, state, chunk)
                load = meter.foreign_cores()
                n_run += 1
                if grown:  # reallocated and recompiled inside the call: not a time of the step
                    regrowths += grown
                    continue
                loads.append(load)
                times.append(dt)
                n_quiet = sum(1 for x in loads if x < QUIET)
                if len(times) >= n_chunks and (n_quiet > 0 or extra >= args.extra_chunks
                                               or waits.left_s <= 0 or not quiet < QUIET):
                    break
                if len(times) >= n_chunks:
                    extra += 1
            times_a, loads_a = np.asarray(times), np.asarray(loads)
            quiet_mask = loads_a < QUIET
            use = quiet_mask if quiet_mask.any() else np.ones_like(quiet_mask)
            steps_total = chunk * n_run
            replay, seq = start, [float(observe(start))]
            for _ in range(n_run):
                replay, obs, _, _ = run_chunk(scene, params, replay, chunk, observe)
                seq.extend(np.asarray(obs).tolist())
            rebuilds = int(np.count_nonzero(np.diff(seq) != 0))
            same_end = bool(np.array_equal(np.asarray(replay.position), np.asarray(state.position)))
            p_end = np.asarray(state.position)
            finite = bool(np.all(np.isfinite(p_end)) and np.all(np.isfinite(np.asarray(state.velocity))))
            idx = np.asarray(state.neighbor.idx)
            res = dict(n=n, model=model, dtype=args.dtype, chunk=chunk, n_chunks=len(times),
                       init_s=t_init, first_call_s=t_first, compile_s=t_compile, chunk_s=times,
                       chunk_other_load=loads, n_quiet_chunks=int(quiet_mask.sum()),
                       psteps_per_s=n * chunk * int(use.sum()) / float(times_a[use].sum()),
                       psteps_per_s_all=n * chunk * len(times) / float(times_a.sum()),
                       psteps_per_s_best=n * chunk / float(times_a.min()),
                       psteps_per_s_worst=n * chunk / float(times_a.max()),
                       rebuilds=rebuilds, steps_observed=steps_total,
                       rebuilds_per_1000=1000.0 * rebuilds / steps_total,
                       k_slots=k_slots, k_slots_final=int(idx.shape[1]),
                       mean_listed=float(np.mean(np.sum(idx < n, axis=1))), regrowths=regrowths,
                       finite=finite, replay_same_end=same_end, z_top_end=float(np.max(p_end[:, 2])),
                       other_load=float(loads_a[use].mean()), waited_s=waits.waited_s)
            print(f"    jaxdem N={n} {model} {args.dtype}: {res['psteps_per_s'] / 1e6:.3f} M p-steps/s "
                  f"(first call {t_first:.1f} s, K={k_slots}, rebuilds {rebuilds}/{steps_total} steps, "
                  f"other load {res['other_load']:.2f} cores)", flush=True)
            results.append(res)
            del state
    write_json(args.json_out, results)


# ----------------------------------------------------------------------------- report


def fmt_m(x):
    return "-" if x is None else f"{x / 1e6:.3f}"


def make_report(machine, configs, jres, lres, args, notes):
    L = ["# jaxdem step throughput", ""] + machine_lines(machine)
    L.append(f"- run: {'--quick' if args.quick else 'full'}; jaxdem: XLA CPU on all {machine['cores']} cores; "
             "LAMMPS: 1 MPI rank x 1 OpenMP thread, double precision")
    L.append("- system: unit spheres (m = 1), x,y-periodic slab above a PlaneWall floor at z = 0, gravity "
             "(0, 0, -1); Hooke, k_n = 2e5, gamma_n = 50, k_t = 2/7 k_n, gamma_t = 0, mu = 0.5, dt = 1e-4, "
             "skin 0.1; jaxdem integrator 'extrapolated' (the default); "
             + ("Scene(monodisperse=True, frozen_grains=False)" if args.monodisperse
                else "the general scene (--general: per-pair radius/mass gathers, frozen masks)"))
    for n, (_, _, _, box, info) in sorted(configs.items()):
        settled = (f"settled {info['settle_steps']} steps with LAMMPS (KE/grain after "
                   f"{info['settle_ke_per_grain']:.1e})" if info.get("settle_steps") else "NOT settled")
        L.append(f"- N = {n}: box {box[0]:.3f} x {box[1]:.3f} (z extent {box[2] + HEADROOM:.0f}); random "
                 f"pack phi = {info['phi']:.3f} in 0 < z < {box[2]:.0f}, {settled}; bulk phi "
                 f"{info['phi_bulk']:.3f} (centres 2 < z < top - 2), top z {info['z_top']:.2f}")
    L.append("")
    L.append("M p-steps/s: million particle-steps per second in steady state, mean over the quiet timed chunks "
             "(other processes < 0.2 cores; all chunks, marked *, when none was quiet), in brackets worst-best "
             "chunk. compile: trace + lowering + XLA compile of the chunk (jax.monitoring); first call = compile "
             "+ one chunk. K: neighbour slots per grain (mean listed). rebuilds per 1000 steps over first + timed "
             "chunks. other load: cores other processes kept busy during the chunks used (quiet/timed chunks). "
             "LAMMPS: atom-steps/s from 'Loop time' (neighbour builds per 1000 steps; other load). "
             "ratio = jaxdem / LAMMPS.")
    L.append("")
    rows = []
    for r in sorted(jres, key=lambda r: (r["n"], MODELS.index(r["model"]), r["dtype"])):
        lm = lres.get((r["n"], LAMMPS_MODEL[r["model"]]))
        if lm is None:
            lcell, ratio = "-", "-"
        elif "error" in lm:
            lcell, ratio = "failed", "-"
        else:
            lcell = (f"{fmt_m(lm['atom_steps_per_s'])} ({1000 * lm['builds'] / lm['steps']:.1f}; "
                     f"{lm['other_load']:.2f})")
            ratio = f"{r['psteps_per_s'] / lm['atom_steps_per_s']:.3f}"
        flag = "" if r["n_quiet_chunks"] else "*"
        if not r["finite"]:
            flag += " NON-FINITE"
        elif not r.get("replay_same_end", True):
            flag += " (replay differs: rebuild count unreliable)"
        elif r["regrowths"]:
            flag += f" ({r['regrowths']} regrowths)"
        rows.append([r["n"], r["model"], r["dtype"], f"{r['chunk']} x {r['n_chunks']}",
                     f"{r['compile_s']:.1f} ({r['first_call_s']:.1f})",
                     f"{fmt_m(r['psteps_per_s'])}{flag} ({fmt_m(r['psteps_per_s_worst'])}-"
                     f"{fmt_m(r['psteps_per_s_best'])})", f"{r['k_slots']} ({r['mean_listed']:.1f})",
                     f"{r['rebuilds_per_1000']:.1f}", f"{r['other_load']:.2f} ({r['n_quiet_chunks']}/{r['n_chunks']})",
                     lcell, ratio])
    L += table(["N", "model", "dtype", "steps x chunks", "compile s (first call)", "M p-steps/s (worst-best)",
                "K (listed)", "rebuilds /1000", "other load (quiet/timed)",
                "LAMMPS M atom-steps/s (builds /1000; other)", "ratio"], rows)
    if notes:
        L.append("")
        L.extend(f"- {x}" for x in notes)
    return "\n".join(L) + "\n"


# ----------------------------------------------------------------------------- main


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=None,
                    help="N values (default 2000 10000 50000; --quick: 2000 10000)")
    ap.add_argument("--quick", action="store_true", help="short chunks, smaller default sizes (smoke test)")
    ap.add_argument("--dtypes", nargs="+", default=["float32", "float64"], choices=["float32", "float64"])
    ap.add_argument("--models", nargs="+", default=list(MODELS), choices=list(MODELS))
    ap.add_argument("--no-lammps", action="store_true", help="skip the LAMMPS runs (settling still uses it)")
    ap.add_argument("--general", dest="monodisperse", action="store_false",
                    help="the general scene (per-pair radius and mass gathers, frozen masks) instead of "
                         "Scene(monodisperse=True, frozen_grains=False)")
    ap.add_argument("--settle-steps", type=int, default=SETTLE_STEPS, help="LAMMPS settling steps (0: none)")
    ap.add_argument("--max-wait", type=float, default=90.0,
                    help="total seconds to wait for other processes to go quiet (per case at most --max-wait-case)")
    ap.add_argument("--max-wait-case", type=float, default=15.0)
    ap.add_argument("--extra-chunks", type=int, default=2,
                    help="extra timed chunks per case when no chunk was quiet")
    ap.add_argument("--out", default=results_path("bench_step.md"), help="the report (.md; the .json beside it)")
    ap.add_argument("--cache", default=CACHE)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--dtype", default="float32", help=argparse.SUPPRESS)
    ap.add_argument("--configs", nargs="*", default=[], help=argparse.SUPPRESS)
    ap.add_argument("--json-out", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.sizes is None:
        args.sizes = [2000, 10000] if args.quick else [2000, 10000, 50000]
    if args.child:
        return child_main(args)

    t_start = time.perf_counter()
    machine = machine_info()
    lmp = machine["lmp"]
    print(f"machine: {machine['cpu']}, {machine['cores']} cores; {machine['date']}", flush=True)
    import numpy as np

    import bench_lammps
    from bench_config import cached_pack

    notes = []
    configs = {}
    tmp = tempfile.mkdtemp(prefix="bench_step_")
    cfg_paths = []
    print("configurations:", flush=True)
    for n in args.sizes:
        pos, vel, omega, box, info = cached_pack(n, PHI, HEIGHT, seed=args.seed, cache_dir=args.cache,
                                                 settle_steps=args.settle_steps, lmp=lmp)
        if not info.get("converged", True):
            notes.append(f"N={n}: FIRE did not reach the overlap tolerance (max overlap {info['max_overlap']:.1e})")
        configs[n] = (pos, vel, omega, box, info)
        p = os.path.join(tmp, f"cfg_{n}.npz")
        np.savez(p, position=pos, velocity=vel, angular_velocity=omega, box=np.asarray(box))
        cfg_paths.append(p)
    if lmp is None and args.settle_steps:
        notes.append("no `lmp`: the packs were not settled under gravity (unloaded, barely touching grains)")

    jres = []
    for dtype in args.dtypes:
        print(f"jaxdem {dtype} (subprocess):", flush=True)
        out = os.path.join(tmp, f"res_{dtype}.json")
        cmd = [sys.executable, os.path.abspath(__file__), "--child", "--dtype", dtype, "--json-out", out,
               "--max-wait", str(args.max_wait / len(args.dtypes)), "--max-wait-case", str(args.max_wait_case),
               "--extra-chunks", str(args.extra_chunks),
               "--configs", *cfg_paths, "--models", *args.models] + (["--quick"] if args.quick else []) + (
                   [] if args.monodisperse else ["--general"])
        p = subprocess.run(cmd)
        if p.returncode != 0 or not os.path.exists(out):
            notes.append(f"jaxdem {dtype} subprocess failed (exit {p.returncode})")
            continue
        with open(out) as f:
            jres.extend(json.load(f))

    lres = {}
    if args.no_lammps:
        notes.append("LAMMPS runs skipped (--no-lammps)")
    elif lmp is None:
        notes.append("LAMMPS runs skipped: no `lmp` on PATH")
        print("LAMMPS: `lmp` not on PATH, skipped", flush=True)
    else:
        print("LAMMPS (1 rank, 1 thread):", flush=True)
        for n in args.sizes:
            pos, vel, omega, box, _ = configs[n]
            chunk, n_chunks = plan_for(n, args.quick)
            steps = chunk * (1 + n_chunks)
            data = os.path.join(tmp, f"data_N{n}.lmp")
            bench_lammps.write_data(data, pos, (box[0], box[1], box[2] + HEADROOM), vel, omega)
            for model in sorted({LAMMPS_MODEL[m] for m in args.models}):
                script = os.path.join(tmp, f"in_N{n}_{model}.lmp")
                with open(script, "w") as f:
                    f.write(bench_lammps.input_script(data, steps, model))
                wait_for_quiet(max_wait_s=min(args.max_wait_case, 5.0))
                meter = LoadMeter()
                r = bench_lammps.run(lmp, script, tmp)
                r["other_load"] = meter.foreign_cores()
                r.pop("output", None)
                lres[(n, model)] = r
                if "error" in r:
                    notes.append(f"LAMMPS N={n} {model} failed: {r['error'][-300:]!r}")
                    print(f"    LAMMPS N={n} {model}: FAILED", flush=True)
                else:
                    print(f"    LAMMPS N={n} {model}: {r['atom_steps_per_s'] / 1e6:.3f} M atom-steps/s "
                          f"({r['steps']} steps, {r['builds']} neighbour builds, "
                          f"other load {r['other_load']:.2f} cores)", flush=True)
        notes.append("LAMMPS 'frictionless' = gran/hooke with xmu = 0 (no frictionless history-free style "
                     "exists; it still evaluates the tangential terms and integrates rotation); 'history' = "
                     "gran/hooke/history 2e5 NULL 50 0 0.5 1, fix wall/gran with the same law; 'history+dashpot' is "
                     "compared with the same LAMMPS run as 'history'.")
        notes.append("LAMMPS runs on 1 core, jaxdem on 2: the ratio is per machine, not per core.")
    git_end = machine_info()["git"]
    if git_end != machine["git"]:
        notes.append(library_note(machine["git"], git_end))
    notes.append(f"timed chunks observe nothing; rebuilds counted in an untimed replay (one 64-row observable per "
                 f"{OBSERVE_EVERY} steps); total benchmark wall time {time.perf_counter() - t_start:.0f} s")
    report = write_text(args.out, make_report(machine, configs, jres, lres, args, notes))
    print()
    print(report)
    write_json(os.path.splitext(args.out)[0] + ".json",
               dict(machine=machine, jaxdem=jres, lammps={f"{k[0]}_{k[1]}": v for k, v in lres.items()},
                    configs={str(n): c[4] for n, c in configs.items()}))
    shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
