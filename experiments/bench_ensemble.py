"""Throughput of one flow-rule fit iteration's workload, run every way jaxdem can, with LAMMPS alongside.

Workload (issue 18): 4 flowing chutes, 2 heights x 2 angles (h = 10 and 16 d; theta = 24 and 26
deg) in a 10 x 5 d box over a rough frozen base, the reference grain (Hooke, k_n = 2e5, gamma_n = 50,
k_t = 2/7 k_n, gamma_t = 0, mu = 0.5, dt = 1e-4 tau), --steps steps each (20,000 by default), in
float32 and float64, with the chute run's observation (`run_chute`: slab sums behind the profiles
every 50 steps, bulk series every 1000) and without (`jaxdem.run`, nothing observed).

Start states (built once, cached under experiments/results/cache/bench_ensemble/ as LAMMPS data
files): per height a pile built and settled by `scenes.chute.build` (seed 0), tilted to 25 deg and
run 20,000 steps so that it flows; each member is that state (read back by
`chute.from_lammps_data`, contact history zero) tilted to its angle. jaxdem runs the default
integrator; LAMMPS velocity Verlet (`nve/sphere`, `fix freeze` on the base) with the same law.

Ways:
- sequential: one `run` / `run_chute` call per member, one after another;
- ensemble: one compiled call per height over its two angles (`scenes.chute.ensemble`,
  `run_chute(thetas=...)`: `lax.map` over the members); members of different heights have
  different grain counts, so they cannot share a batch;
- sharded: the same ensembles in a process with two XLA host devices
  (`--xla_force_host_platform_device_count=2`), one member per device (`shard_map`);
- 2 processes: two jaxdem processes at once, each pinned to one core (`taskset`), each running
  one member of each height sequentially (process-level parallelism, a lead of the issue);
- LAMMPS: two single-core processes (1 MPI rank, OMP_NUM_THREADS=1), each running two members.

Timing: every jaxdem call runs its steps in chunks of 1000. Each call (a member, or a height's
ensemble) runs in both modes in the same worker process, alternating: a first call of each mode
(its first chunk, trace, compile and 1000 steps, is the first-chunk time), then --blocks blocks
of --steps / --blocks steps per mode in the order unobserved, observed, then observed,
unobserved, ..., each from the same start; the steady rate is over each block's later chunks
(mobile particle-steps per second, summed over what ran at once). Pairing the modes so makes
their ratio immune to this host's speed moving between cases (the modes ran minutes apart
before, in separate processes). LAMMPS: atom-steps/s from its "Loop time" (counting the mobile
atoms, as jaxdem's rates do). Other load: cores other processes kept busy.

    python experiments/bench_ensemble.py [--steps 20000] [--blocks 4] [--dtypes float32 float64] [--rounds 2] [--quick]

Every case runs --rounds times (the second round in the reverse order): this host's speed
moves by more than some of the differences measured here between runs minutes apart.

Writes experiments/results/bench_ensemble.{md,json}.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
from harness import (CACHE, LoadMeter, lammps_chute_fixes, lammps_hooke_pile, machine_info, machine_lines,  # noqa: E402
                     results_path, table, write_json, write_text)

HEIGHTS = (10.0, 16.0)
THETAS = (24.0, 26.0)
BOX = dict(lx=10.0, ly=5.0)
PREP_THETA, PREP_STEPS = 25.0, 100_000
CHUNK = 1000
PROFILE_EVERY = 50
DATA = os.path.join(CACHE, "bench_ensemble")
# the members of each of two concurrent processes: one of each height
HALVES = (((HEIGHTS[0], THETAS[0]), (HEIGHTS[1], THETAS[1])), ((HEIGHTS[0], THETAS[1]), (HEIGHTS[1], THETAS[0])))


def data_path(h):
    return os.path.join(DATA, f"h{h:g}.data")


# ----------------------------------------------------------------------------- workers (child processes)


def _setup(dtype):
    import jax
    if dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    return jax


def prepare():
    """The flowing start state of each height, written as LAMMPS data files."""
    import jaxdem
    from jaxdem import io
    from jaxdem.scenes import chute as CH
    os.makedirs(DATA, exist_ok=True)
    for h in HEIGHTS:
        if os.path.exists(data_path(h)):
            continue
        c = CH.build(CH.ChuteConfig(theta=PREP_THETA, height=h, base="rough", seed=0, **BOX))
        state, _, _ = jaxdem.run(c.scene, c.params, c.state, PREP_STEPS, chunk=CHUNK)
        tmp = data_path(h) + ".part"
        io.write_lammps_data(tmp, state, c.scene)
        os.replace(tmp, data_path(h))
        vx = float(np.asarray(state.velocity)[~np.asarray(state.frozen), 0].mean())
        print(f"h = {h:g}: {int((~np.asarray(state.frozen)).sum())} mobile grains, mean v_x {vx:.3f} d/tau "
              f"after {PREP_STEPS} steps at {PREP_THETA:g} deg", flush=True)


def _member(h, theta, dtype):
    import jax.numpy as jnp
    from jaxdem.scenes import chute as CH
    return CH.from_lammps_data(data_path(h), frozen_type=2, theta=theta,
                               dtype=jnp.float64 if dtype == "float64" else jnp.float32)


def _run_rate(scene, params, state, steps, ensemble):
    """`jaxdem.run` in chunks, nothing observed: (first-chunk s, s over the later chunks)."""
    import jaxdem
    marks = []
    t0 = time.perf_counter()
    jaxdem.run(scene, params, state, steps, chunk=CHUNK, ensemble=ensemble,
               progress=lambda done, s, o: marks.append(time.perf_counter()))
    return marks[0] - t0, marks[-1] - marks[0]


def _chute_rate(chute, steps, thetas=None):
    """`run_chute` (profiles every PROFILE_EVERY steps): (first-chunk s, s over the later chunks)."""
    from jaxdem.app import chute_run as CR
    t0 = time.perf_counter()
    res = CR.run_chute(chute, steps, sample_every=CHUNK, profile_every=PROFILE_EVERY, thetas=thetas)
    wall = time.perf_counter() - t0
    members = 1 if thetas is None else len(thetas)
    steady = res["n_mobile"] * (steps - CHUNK) * members / res["particle_steps_per_s"]
    return wall - steady, steady


def _paired(unobserved, observed, steps, blocks):
    """Both modes of one call in the same process, alternating: a first call of each (its
    first chunk: trace, compile and 1000 steps), then `blocks` blocks of steps // blocks
    steps per mode in the order A B, B A, ... from the same start, each block's first chunk
    left out of the steady time. Returns {mode: (first-chunk s, steady s, steady steps)}."""
    modes = dict(unobserved=unobserved, observed=observed)
    first = {m: f(2 * CHUNK)[0] for m, f in modes.items()}
    steady = dict.fromkeys(modes, 0.0)
    for b in range(blocks):
        for m in (list(modes) if b % 2 == 0 else list(modes)[::-1]):
            steady[m] += modes[m](steps // blocks)[1]
    return {m: (first[m], steady[m], blocks * (steps // blocks - CHUNK)) for m in modes}


def worker(args):
    jax = _setup(args.dtype)
    from jaxdem.scenes import chute as CH
    members = [tuple(float(x) for x in m.split(":")) for m in args.members.split(",")]
    meter = LoadMeter()
    t_start = time.perf_counter()
    calls = dict(unobserved=[], observed=[])
    if args.way in ("sequential", "processes"):
        groups = [([(h, theta)], None) for h, theta in members]
    else:  # ensemble, sharded: one call per height over its angles
        groups = [([(h, t) for hh, t in members if hh == h], [t for hh, t in members if hh == h])
                  for h in sorted({m[0] for m in members})]
    for group, thetas in groups:
        c = _member(group[0][0], group[0][1], args.dtype)
        n = int((~np.asarray(c.state.frozen)).sum()) * len(group)
        if thetas is None:
            unobserved = lambda k, c=c: _run_rate(c.scene, c.params, c.state, k, False)
        else:
            scene, params, state, _ = CH.ensemble([c], thetas=thetas)
            unobserved = lambda k, a=(scene, params, state): _run_rate(*a, k, True)
        observed = lambda k, c=c, thetas=thetas: _chute_rate(c, k, thetas)
        for mode, (first, steady, steps) in _paired(unobserved, observed, args.steps, args.blocks).items():
            calls[mode].append(dict(members=[list(m) for m in group], mobile=n, first_s=first, steady_s=steady,
                                    steady_steps=steps))
    wall = time.perf_counter() - t_start
    print(json.dumps(dict(way=args.way, dtype=args.dtype, devices=jax.device_count(), wall_s=wall,
                          other_load=meter.foreign_cores(),
                          modes={mode: dict(calls=cs, steady_s=sum(c["steady_s"] for c in cs),
                                            steady_particle_steps=sum(c["mobile"] * c["steady_steps"] for c in cs))
                                 for mode, cs in calls.items()})))


# ----------------------------------------------------------------------------- driver


def _worker_cmd(way, dtype, steps, blocks, members, core=None):
    cmd = [sys.executable, os.path.abspath(__file__), "--worker", way, "--dtype", dtype, "--steps", str(steps),
           "--blocks", str(blocks), "--members", ",".join(f"{h:g}:{t:g}" for h, t in members)]
    return (["taskset", "-c", str(core)] + cmd) if core is not None else cmd


def _env(way):
    env = dict(os.environ)
    if way == "sharded":
        env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2").strip()
    return env


def _last_json(text):
    return json.loads(text.strip().splitlines()[-1])


def run_jaxdem(way, dtype, steps, blocks):
    """One way on all members, both modes (unobserved, observed) in the same workers: one
    result per mode, each with the workers' calls and the aggregate steady rate."""
    members = [(h, t) for h in HEIGHTS for t in THETAS]
    meter = LoadMeter()
    t0 = time.perf_counter()
    if way == "processes":
        procs = [subprocess.Popen(_worker_cmd(way, dtype, steps, blocks, half, core=k), stdout=subprocess.PIPE,
                                  text=True, env=_env(way)) for k, half in enumerate(HALVES)]
        reports = []
        for p in procs:
            out, _ = p.communicate()
            if p.returncode:
                raise RuntimeError(f"worker {way} {dtype} failed (exit {p.returncode})")
            reports.append(_last_json(out))
    else:
        p = subprocess.run(_worker_cmd(way, dtype, steps, blocks, members), capture_output=True, text=True,
                           env=_env(way))
        if p.returncode:
            raise RuntimeError(f"worker {way} {dtype} failed:\n{p.stderr[-3000:]}")
        reports = [_last_json(p.stdout)]
    wall = time.perf_counter() - t0
    load = meter.foreign_cores()
    results = []
    for mode in ("unobserved", "observed"):
        # processes: the two ran at once, so the aggregate steady rate is the sum of their rates
        rate = sum(r["modes"][mode]["steady_particle_steps"] / r["modes"][mode]["steady_s"] for r in reports)
        calls = [c for r in reports for c in r["modes"][mode]["calls"]]
        results.append(dict(way=way, dtype=dtype, observed=mode == "observed", wall_s=wall, steady_rate=rate,
                            calls=calls, devices=reports[0]["devices"], first_s=[c["first_s"] for c in calls],
                            per_member_s=[c["steady_s"] * steps / c["steady_steps"] / len(c["members"])
                                          for c in calls], other_load=load))
    return results


def lammps_input(theta, steps):
    return lammps_hooke_pile("member.data", 2e5, 50.0, 0.5) + lammps_chute_fixes(theta) + f"""\
timestep 0.0001
thermo {CHUNK}
run {steps}
"""


def mobile_atoms(h):
    """Atoms of type 1 (mobile) in a height's data file."""
    with open(data_path(h)) as f:
        text = f.read()
    rows = text.split("Atoms # sphere")[1].split("Velocities")[0].split("\n")
    return sum(1 for r in rows if len(r.split()) > 1 and r.split()[1] == "1")


def run_lammps(steps, workdir):
    """Two single-core LAMMPS processes at once, each running two members one after the other."""
    lmp = shutil.which("lmp")
    if lmp is None:
        return None
    script = []
    for k, half in enumerate(HALVES):
        lines = []
        for h, t in half:
            d = os.path.join(workdir, f"p{k}_h{h:g}_t{t:g}")
            os.makedirs(d, exist_ok=True)
            shutil.copy(data_path(h), os.path.join(d, "member.data"))
            with open(os.path.join(d, "in.member"), "w") as f:
                f.write(lammps_input(t, steps))
            lines.append(f"cd {d} && taskset -c {k} {lmp} -in in.member -log none -nocite > out.txt 2>&1")
        script.append(" && ".join(lines))
    meter = LoadMeter()
    t0 = time.perf_counter()
    procs = [subprocess.Popen(["bash", "-c", s], env=dict(os.environ, OMP_NUM_THREADS="1")) for s in script]
    if any(p.wait() for p in procs):
        raise RuntimeError(f"a LAMMPS run failed (see {workdir})")
    wall = time.perf_counter() - t0
    runs = []
    for k, half in enumerate(HALVES):
        for h, t in half:
            out = open(os.path.join(workdir, f"p{k}_h{h:g}_t{t:g}", "out.txt")).read()
            m = re.findall(r"Loop time of ([0-9.eE+-]+) on (\d+) procs for (\d+) steps with (\d+) atoms", out)
            loop, nsteps, natoms = float(m[-1][0]), int(m[-1][2]), int(m[-1][3])
            builds = re.findall(r"Neighbor list builds = (\d+)", out)
            runs.append(dict(process=k, h=h, theta=t, loop_s=loop, steps=nsteps, atoms=natoms,
                             builds=int(builds[-1]) if builds else None))
    # mobile atom-steps, as jaxdem's rates count them (the base is in LAMMPS's loops but not integrated)
    rate = sum(sum(mobile_atoms(r["h"]) * r["steps"] for r in runs if r["process"] == k)
               / sum(r["loop_s"] for r in runs if r["process"] == k) for k in range(2))
    return dict(wall_s=wall, rate=rate, runs=runs, other_load=meter.foreign_cores())


def report(machine, results, lammps, args):
    lines = ["# One flow-rule fit iteration's workload: 4 flowing chutes, every way to run them", "",
             f"Written by `python experiments/bench_ensemble.py{' --quick' if args.quick else ''}` "
             f"(issue 18). Members: h = {', '.join(f'{h:g}' for h in HEIGHTS)} d x theta = "
             f"{', '.join(f'{t:g}' for t in THETAS)} deg, {BOX['lx']:g} x {BOX['ly']:g} d box, rough frozen base, "
             f"Hooke k_n = 2e5, gamma_n = 50, mu = 0.5, dt = 1e-4 tau, {args.steps} steps each, from flowing "
             f"states (a settled pile run {PREP_STEPS} steps at {PREP_THETA:g} deg). Observed: `run_chute` "
             f"(slab sums every {PROFILE_EVERY} steps, bulk series every {CHUNK}); unobserved: `jaxdem.run`; "
             f"both modes in the same worker, alternating in {args.blocks} blocks of {args.steps // args.blocks} "
             "steps per mode and call.", ""]
    lines += machine_lines(machine) + [""]
    if lammps is not None:
        n_atoms = {(r["h"], r["theta"]): r["atoms"] for r in lammps["runs"]}
        lines += [f"LAMMPS (2 single-core processes, 2 members each, double precision, once per round before "
                  f"jaxdem's cases): {lammps['rate'] / 1e6:.3f} M mobile atom-steps/s in aggregate, the mean of "
                  f"rounds {', '.join(f'{r / 1e6:.3f}' for r in lammps['rates'])} (of the "
                  f"{sum(n_atoms.values())} atoms of the 4 members, the "
                  f"{sum(mobile_atoms(h) for h, _ in n_atoms)} mobile ones counted), wall {lammps['wall_s']:.1f} s, "
                  "other load in the first round "
                  f"{lammps['other_load']:.2f} cores; neighbour builds per member "
                  + ", ".join(f"h {r['h']:g} theta {r['theta']:g}: {r['builds']}" for r in lammps["runs"]) + ".", ""]
    head = ["dtype", "way", "observed", "round", "devices", "wall s (both modes, all calls)",
            "first chunk s (compile + 1000 steps), per call",
            "steady M p-steps/s (aggregate)", "steady s per member", "ratio to LAMMPS (mean)", "other load (cores)"]
    rows = []
    for r in sorted(results, key=lambda r: (r["dtype"], args.ways.index(r["way"]), r["observed"], r["round"])):
        rows.append([r["dtype"], r["way"], "yes" if r["observed"] else "no", r["round"], r["devices"],
                     f"{r['wall_s']:.1f}", ", ".join(f"{x:.1f}" for x in r["first_s"]),
                     f"{r['steady_rate'] / 1e6:.3f}", ", ".join(f"{x:.1f}" for x in r["per_member_s"]),
                     f"{r['steady_rate'] / lammps['rate']:.3f}" if lammps else "-", f"{r['other_load']:.2f}"])
    lines += table(head, rows)
    lines += ["", "Per case, over the rounds (steady M p-steps/s, lowest-highest; observed / unobserved of the "
              "same way and dtype, from the round means):", ""]
    summary = []
    for dtype in args.dtypes:
        for way in args.ways:
            rate = {obs: [r["steady_rate"] / 1e6 for r in results
                          if (r["dtype"], r["way"], r["observed"]) == (dtype, way, obs)] for obs in (False, True)}
            ratio = np.mean(rate[True]) / np.mean(rate[False])
            summary.append([dtype, way, f"{min(rate[False]):.2f}-{max(rate[False]):.2f}",
                            f"{min(rate[True]):.2f}-{max(rate[True]):.2f}", f"{ratio:.2f}",
                            f"{np.mean(rate[False]) * 1e6 / lammps['rate']:.3f}" if lammps else "-"])
    lines += table(["dtype", "way", "unobserved", "observed", "observed / unobserved",
                    "unobserved / LAMMPS (means)"], summary)
    lines += ["", "- steady M p-steps/s: mobile particle-steps per second after each call's first chunk, summed "
              "over what ran at once (the two processes of '2 processes'); LAMMPS's rate counts the same mobile "
              "grains (its loops also visit the base atoms, which it does not integrate).",
              "- wall s: the whole way, processes started, piles read, every compile included.",
              "- per call: sequential and 2 processes make one call per member (the second member of a "
              "height reuses the first's compiled code in the same process); ensemble and sharded one per height."]
    return "\n".join(lines) + "\n"


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=20_000)
    ap.add_argument("--dtypes", nargs="+", default=["float32", "float64"], choices=["float32", "float64"])
    ap.add_argument("--ways", nargs="+", default=["sequential", "ensemble", "sharded", "processes"],
                    choices=["sequential", "ensemble", "sharded", "processes"])
    ap.add_argument("--rounds", type=int, default=2, help="times each case runs (alternating order), >= 1")
    ap.add_argument("--quick", action="store_true",
                    help="4000 steps in 2 blocks, float32 only, one round (a smoke test)")
    ap.add_argument("--out", default=None, help="results folder (default experiments/results)")
    ap.add_argument("--worker", default=None, dest="way", help=argparse.SUPPRESS)
    ap.add_argument("--dtype", default="float32", help=argparse.SUPPRESS)
    ap.add_argument("--members", default="", help=argparse.SUPPRESS)
    ap.add_argument("--blocks", type=int, default=4,
                    help="alternating blocks per mode and call (observed and unobserved in the same process)")
    args = ap.parse_args()
    if args.way == "prepare":
        return prepare()
    if args.way:
        return worker(args)
    if args.quick:
        args.steps, args.blocks, args.dtypes, args.rounds = 4000, 2, ["float32"], 1
    if args.rounds < 1:
        ap.error(f"--rounds must be >= 1, got {args.rounds}")
    if args.blocks < 1:
        ap.error(f"--blocks must be >= 1, got {args.blocks}")
    if args.steps % (args.blocks * CHUNK) or args.steps // args.blocks < 2 * CHUNK:
        ap.error(f"--steps must be a multiple of --blocks x {CHUNK} with >= {2 * CHUNK} steps per block, got "
                 f"--steps {args.steps} --blocks {args.blocks}")
    machine = machine_info()
    subprocess.run([sys.executable, os.path.abspath(__file__), "--worker", "prepare"], check=True)
    import tempfile
    results, lammps_rounds = [], []
    for round_ in range(args.rounds):  # the same cases again, in the reverse order every other round
        with tempfile.TemporaryDirectory() as tmp:
            lm = run_lammps(args.steps, tmp)
        if lm:
            lammps_rounds.append(lm)
            print(f"round {round_ + 1}: LAMMPS: {lm['rate'] / 1e6:.3f} M mobile atom-steps/s (2 processes), "
                  f"wall {lm['wall_s']:.1f} s", flush=True)
        cases = [(dtype, way) for dtype in args.dtypes for way in args.ways]
        for dtype, way in (cases if round_ % 2 == 0 else cases[::-1]):
            for r in run_jaxdem(way, dtype, args.steps, args.blocks):
                r["round"] = round_ + 1
                results.append(r)
                print(f"round {round_ + 1}: {dtype} {way} observed={r['observed']}: "
                      f"{r['steady_rate'] / 1e6:.3f} M p-steps/s, wall (both modes) {r['wall_s']:.1f} s, first chunks "
                      f"{[round(x, 1) for x in r['first_s']]}, other load {r['other_load']:.2f}", flush=True)
    lammps = None
    if lammps_rounds:
        rates = [r["rate"] for r in lammps_rounds]
        lammps = dict(lammps_rounds[0], rate=float(np.mean(rates)), rates=rates, rounds=lammps_rounds)
    out = dict(machine=machine, steps=args.steps, heights=HEIGHTS, thetas=THETAS, box=BOX, lammps=lammps,
               jaxdem=results)
    write_json(results_path("bench_ensemble.json", args.out), out)
    print(write_text(results_path("bench_ensemble.md", args.out), report(machine, results, lammps, args)))


if __name__ == "__main__":
    main()
