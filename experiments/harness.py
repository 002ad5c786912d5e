"""What the experiments share: where results go, the machine they ran on, the CPU time
other processes took while they measured, timing, and writing JSON and markdown.

Load metering: `LoadMeter` samples /proc/stat (all CPUs) and our own CPU time (this
process and its waited-for children); `foreign_cores` = (busy CPU seconds of the
machine - ours) / wall seconds, i.e. how many cores other processes kept busy on
average. A measurement is "quiet" when that is below `QUIET` cores.

Nothing here imports jax at module level: scripts that switch x64 on do so first.
"""
from __future__ import annotations

import contextlib
import datetime
import importlib.metadata
import json
import os
import platform
import re
import shutil
import subprocess
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
RESULTS = os.path.join(HERE, "results")
CACHE = os.path.join(RESULTS, "cache")
QUIET = 0.2  # cores of other load below which a timed span counts as quiet

_TCK = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


# ----------------------------------------------------------------------------- machine


def git_revision():
    """Short HEAD revision, with a mark when jaxdem/ has uncommitted changes (None outside git)."""
    try:
        rev = subprocess.run(["git", "-C", ROOT, "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "-C", ROOT, "status", "--porcelain", "--", "jaxdem"], capture_output=True,
                               text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return f"{rev}{' + uncommitted changes in jaxdem/' if dirty else ''}" if rev else None


def git(*args, cwd=ROOT):
    """A git command's output in the repo (raises on failure)."""
    return subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True, check=True).stdout.strip()


@contextlib.contextmanager
def worktree_of(ref):
    """A temporary detached `git worktree` of revision ref: yields its path, removes it after."""
    with tempfile.TemporaryDirectory() as tmp:
        tree = os.path.join(tmp, "tree")
        git("worktree", "add", "--detach", tree, ref)
        try:
            yield tree
        finally:
            git("worktree", "remove", "--force", tree)


def ab_order(round_, tree_a):
    """The (label, tree) runs of an A/B round: A, B in even rounds, B, A in odd ones, so
    neither side always runs first (B: this checkout)."""
    order = (("A", tree_a), ("B", ROOT))
    return order if round_ % 2 == 0 else order[::-1]


def lammps_version(lmp):
    """The version line of `lmp -h` (None without `lmp`)."""
    if not lmp:
        return None
    try:
        out = subprocess.run([lmp, "-h"], capture_output=True, text=True, timeout=30).stdout
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    m = re.search(r"Large-scale Atomic/Molecular Massively Parallel Simulator - (.*)", out)
    return m.group(1).strip() if m else "unknown"


def machine_info():
    """CPU model and flags, cores, Python, platform, package versions, LAMMPS, git
    revision, load average and date: what a results file records of where it was made."""
    cpu, flags = "unknown", ""
    try:
        with open("/proc/cpuinfo") as f:
            txt = f.read()
        m = re.search(r"^model name\s*:\s*(.*)$", txt, re.M)
        cpu = m.group(1).strip() if m else cpu
        fam = re.search(r"^cpu family\s*:\s*(\d+)", txt, re.M)
        mod = re.search(r"^model\s*:\s*(\d+)", txt, re.M)
        fl = re.search(r"^flags\s*:\s*(.*)$", txt, re.M)
        if fam and mod:
            cpu += f" (family {fam.group(1)}, model {mod.group(1)})"
        if fl:
            have = set(fl.group(1).split())
            flags = " ".join(f for f in ("avx2", "fma", "avx512f", "amx_tile") if f in have)
    except OSError:
        pass
    vers = {}
    for p in ("jax", "jaxlib", "jax-md", "numpy"):
        try:
            vers[p] = importlib.metadata.version(p)
        except importlib.metadata.PackageNotFoundError:
            vers[p] = "absent"
    lmp = shutil.which("lmp")
    try:
        load = os.getloadavg()
    except OSError:
        load = None
    return dict(cpu=cpu, cpu_flags=flags, cores=os.cpu_count(), python=platform.python_version(),
                platform=platform.platform(), versions=vers, lammps=lammps_version(lmp), lmp=lmp, git=git_revision(),
                loadavg_start=load, date=datetime.datetime.now().astimezone().isoformat(timespec="seconds"))


def machine_lines(machine):
    """Markdown bullets: date and git revision, CPU, versions."""
    v = machine["versions"]
    return [f"- date: {machine['date']}; jaxdem at git {machine['git'] or 'unknown'}",
            f"- machine: {machine['cpu']}, {machine['cores']} cores ({machine['cpu_flags']}); {machine['platform']}, "
            f"Python {machine['python']}; load average at start "
            f"{', '.join(f'{x:.2f}' for x in machine['loadavg_start'] or [])}",
            f"- jax {v['jax']}, jaxlib {v['jaxlib']}, jax-md {v['jax-md']}, numpy {v['numpy']}; "
            f"LAMMPS {machine['lammps'] or 'not found'}"]


def library_note(old, new):
    """What changed in jaxdem/ between two `git_revision()`s taken at the start and end of a run."""
    ro, rn = (old or "?").split()[0], (new or "?").split()[0]
    files = []
    if ro != rn:
        p = subprocess.run(["git", "-C", ROOT, "diff", "--name-only", ro, rn, "--", "jaxdem"],
                           capture_output=True, text=True, timeout=30)
        files = p.stdout.split() if p.returncode == 0 else ["(git diff failed)"]

    def dirty(g):
        return "uncommitted" in (g or "")

    same = not files and not dirty(old) and not dirty(new)
    return (f"git HEAD moved {ro} -> {rn} during the run (commits by others); files under jaxdem/ changed between "
            f"them: {', '.join(files) if files else 'none'}; uncommitted changes in jaxdem/ at start / end: "
            f"{'yes' if dirty(old) else 'no'} / {'yes' if dirty(new) else 'no'}"
            + (" - the measured library code was the same throughout." if same else
               " - WARNING: parts of the run may have used different library code."))


# ----------------------------------------------------------------------------- load


def _busy_seconds():
    try:
        with open("/proc/stat") as f:
            parts = f.readline().split()[1:]
    except OSError:
        return None
    v = [int(x) for x in parts]
    # user nice system idle iowait irq softirq steal guest guest_nice
    busy = v[0] + v[1] + v[2] + v[5] + v[6] + (v[7] if len(v) > 7 else 0)
    return busy / _TCK


def _own_seconds():
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


class LoadMeter:
    """Cores other processes kept busy since `start()` (called on construction)."""

    def __init__(self):
        self.start()

    def start(self):
        self.t0, self.b0, self.o0 = time.perf_counter(), _busy_seconds(), _own_seconds()

    def foreign_cores(self):
        b1 = _busy_seconds()
        if b1 is None or self.b0 is None:
            return float("nan")
        wall = time.perf_counter() - self.t0
        own = _own_seconds() - self.o0
        return max(0.0, (b1 - self.b0 - own) / max(wall, 1e-9))


def wait_for_quiet(threshold=0.25, sample_s=1.0, max_wait_s=20.0):
    """Waits (up to max_wait_s) until other processes use < threshold cores over a sample.
    Returns (foreign cores of the last sample, seconds waited)."""
    t0 = time.perf_counter()
    while True:
        m = LoadMeter()
        time.sleep(sample_s)
        f = m.foreign_cores()
        waited = time.perf_counter() - t0
        if not (f >= threshold) or waited >= max_wait_s:
            return f, waited


class QuietWait:
    """Bounded waiting for a quiet machine before each measurement: at most `per_case_s`
    each time and `total_s` over the run."""

    def __init__(self, total_s, per_case_s):
        self.total_s, self.per_case_s, self.left_s = total_s, per_case_s, total_s

    def wait(self):
        """Waits; returns the other load of the last sample (cores)."""
        quiet, waited = wait_for_quiet(threshold=QUIET, max_wait_s=min(self.per_case_s, self.left_s))
        self.left_s = max(0.0, self.left_s - waited)
        return quiet

    def meter(self):
        """Waits, then starts a LoadMeter."""
        self.wait()
        return LoadMeter()

    @property
    def waited_s(self):
        return self.total_s - self.left_s


# ----------------------------------------------------------------------------- timing


def timed(fn, *args):
    """(fn(*args), wall seconds until its jax arrays are ready)."""
    import jax
    t = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    return out, time.perf_counter() - t


def best_time(fn, *args, reps=10, rounds=3, max_wait_s=10.0):
    """Best wall time of `fn(*args)` (after one warm-up call) over `rounds` rounds of
    `reps` calls, each round after waiting for a quiet machine; only quiet rounds count
    when there are any. Returns (seconds, quiet rounds)."""
    timed(fn, *args)
    best_quiet, best_any, n_quiet = float("inf"), float("inf"), 0
    for _ in range(rounds):
        wait_for_quiet(max_wait_s=max_wait_s)
        timed(fn, *args)  # wake the thread pool, warm the caches
        meter = LoadMeter()
        t = min(timed(fn, *args)[1] for _ in range(reps))
        best_any = min(best_any, t)
        if meter.foreign_cores() < QUIET:
            n_quiet += 1
            best_quiet = min(best_quiet, t)
    return (best_quiet if n_quiet else best_any), n_quiet


# ----------------------------------------------------------------------------- output


def results_path(name, results=None):
    """`name` under `results` (default experiments/results/), the folder created."""
    folder = results or RESULTS
    os.makedirs(folder, exist_ok=True)
    return os.path.join(folder, name)


def write_json(path, obj):
    """`jaxdem.io.jsonable(obj)` as indented JSON (NaN and inf become null)."""
    from jaxdem.io import jsonable
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w") as f:
        json.dump(jsonable(obj), f, indent=1)


def write_text(path, text):
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w") as f:
        f.write(text)
    return text


def table(header, rows):
    """Markdown table lines: a header row, the rule, one line per row (cells as given)."""
    def line(cells):
        return "|" + "|".join(f" {c} " if str(c) else " " for c in cells) + "|"

    return [line(header), "|" + "---|" * len(header)] + [line(row) for row in rows]


def hooke_damping(k_n, e_n):
    """gamma_n (1/tau) giving restitution e_n to a Hooke pair of unit grains (m_eff = 1/2),
    and the contact time t_c: with omega_0^2 = 2 k_n and L = -ln e_n,
    gamma_n = 2 omega_0 L / sqrt(pi^2 + L^2), t_c = pi / sqrt(omega_0^2 - gamma_n^2 / 4)."""
    import math
    w0 = math.sqrt(2.0 * k_n)
    L = -math.log(e_n)
    gamma = 2.0 * w0 * L / math.sqrt(math.pi ** 2 + L ** 2)
    return gamma, math.pi / math.sqrt(w0 ** 2 - gamma ** 2 / 4.0)


# the first lines of every chute input: units lj, sphere atoms, x and y periodic over a free z
LAMMPS_SPHERE_HEADER = """units lj
atom_style sphere
atom_modify map array
boundary p p fm
newton off
comm_modify vel yes
"""


def lammps_hooke_pile(data_file, k_n, gamma_n, mu, processors=False):
    """The opening of a LAMMPS input for a pile read from `data_file` (LAMMPS_SPHERE_HEADER,
    `gran/hooke/history` with k_t = 2/7 k_n, gamma_t = 0, damping on): lines up to
    `pair_coeff`, ending in a newline. `processors * * 1` for 2-rank runs of a
    `boundary p p fm` box."""
    return LAMMPS_SPHERE_HEADER + f"""{"processors * * 1" + chr(10) if processors else ""}read_data {data_file}
pair_style gran/hooke/history {k_n!r} NULL {gamma_n!r} 0.0 {mu!r} 1
pair_coeff * *
"""


def lammps_chute_fixes(theta):
    """LAMMPS lines after `lammps_hooke_pile` for a chute tilted to theta (degrees): skin
    0.1 binned list rebuilt when needed (base-base pairs excluded), type 1 integrated
    (`nve/sphere`), type 2 the base (`fix freeze`: infinite mass in contacts, as jaxdem's
    frozen grains), gravity (sin theta, 0, -cos theta); ends in a newline."""
    import math
    th = math.radians(theta)
    return f"""neighbor 0.1 bin
neigh_modify delay 0 every 1 check yes exclude type 2 2
group flow type 1
group base type 2
fix freeze base freeze
fix integrate flow nve/sphere
fix g flow gravity 1.0 vector {math.sin(th)!r} 0.0 {-math.cos(th)!r}
"""


def run_lammps_thermo(script, name="in.lammps", timeout=300):
    """Runs a LAMMPS input `script` in a temporary folder; its screen output (str), or
    None when `lmp` is not on PATH."""
    import shutil
    import subprocess
    import tempfile
    lmp = shutil.which("lmp")
    if lmp is None:
        return None
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, name)
        with open(path, "w") as f:
            f.write(script)
        return subprocess.run([lmp, "-in", path, "-log", "none"], capture_output=True, text=True, cwd=d,
                              timeout=timeout, check=True).stdout


# ----------------------------------------------------------------------------- precisions


def cast(tree, dtype):
    """Every floating array of a pytree as `dtype` (jax imported here, see the module
    docstring)."""
    import jax
    import jax.numpy as jnp
    return jax.tree.map(lambda a: a.astype(dtype) if jnp.issubdtype(a.dtype, jnp.floating) else a, tree)


def as_precision(scene, params, state, dtype, compensated):
    """(scene, params, state) of a float64 `state` in `dtype`; compensated: the scene with
    `compensated_positions` and the float64 positions' rounding as the starting residual."""
    import jax.numpy as jnp
    low = cast(state, dtype)
    if compensated:
        low = low.replace(position_residual=(state.position - low.position.astype(jnp.float64)).astype(dtype))
    return scene.replace(compensated_positions=compensated), cast(params, dtype), low
