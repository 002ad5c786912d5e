"""The `jaxdem` command: bad input fails first, in one line naming the option (exit 2),
before the engine is imported or any work starts; files are never lost or overwritten;
short runs report what they have.

Through `jaxdem.cli.main(argv)` with capsys. The checks that must not start the
engine run with `chute.build`, `chute_run.run_chute` and `collision.collide` replaced by
functions that fail the test. One tiny chute run (module fixture, ~20 s) serves the
file tests.
"""
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from jaxdem.app import chute_run as CR
from jaxdem.app.cli import build_parser, main
from jaxdem.scenes import chute as CH
from jaxdem.scenes import collision as C

TINY = ["--lx", "4", "--ly", "4", "--height", "3", "--sample-every", "500"]
FIXTURE = os.path.join(os.path.dirname(__file__), "data", "steady_chute.h5")


@pytest.fixture
def no_engine(monkeypatch):
    """The engine's entry points fail the test if a check lets a job start."""
    def ran(*args, **kwargs):
        raise AssertionError("the job started")
    for module, name in ((CH, "build"), (CR, "run_chute"), (CR, "resume_chute"), (C, "collide")):
        monkeypatch.setattr(module, name, ran)


def _error(capsys, argv):
    """main(argv)'s exit status 2 and its one stderr line."""
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


@pytest.mark.parametrize("argv, message", [
    (["collide", "--mu", "-1"], "--mu must be >= 0, got -1"),
    (["collide", "--mu", "nan"], "--mu must be >= 0, got nan"),
    (["chute", "--mu", "-1"], "--mu must be >= 0, got -1"),
    (["chute", "--k-n", "-1"], "--k-n must be > 0, got -1"),
    (["chute", "--gamma-n", "-inf"], "--gamma-n must be >= 0, got -inf"),
    (["chute", "--k-t", "-3"], "--k-t must be >= 0"),
    (["chute", "--dt", "-1e-4"], "--dt must be > 0, got -1e-4"),  # a negative number is a value, refused by range
    (["chute", "--dt", "0"], "--dt must be > 0, got 0"),
    (["chute", "--theta", "95"], "--theta must be in [0, 90), got 95"),
    (["chute", "--lx", "2"], "--lx must be >= 3.5, got 2"),
    (["chute", "--polydispersity", "0.5"], "--polydispersity must be in [0, 0.5), got 0.5"),
    (["chute", "--steps", "10x"], "--steps must be a whole number >= 1, got '10x'"),
    (["chute", "--steps", "0"], "--steps must be a whole number >= 1, got 0"),
    (["sweep", "--theta", "20,95"], "--theta must be start:stop:count or a comma list of angles in [0, 90) "
                                    "degrees: 95 is not in [0, 90)"),
    (["sweep", "--theta", "a:b:3"], "'a' is not a number"),
    (["sweep", "--theta", "20:24:x"], "count 'x' is not a whole number >= 1"),
    (["sweep", "--seeds", "0,x"], "--seeds/--seed must be a comma list of distinct whole numbers >= 0, got '0,x'"),
    (["sweep", "--seeds", "1,1"], "repeats a seed"),
    (["collide", "--v-normal", "-1"], "--v-normal must be > 0, got -1"),
    (["collide", "--radius-ratio", "0"], "--radius-ratio must be in (0, 1000], got 0"),
    (["chute", "--bogus"], "unrecognized arguments: --bogus"),
])
def test_bad_option_values_fail_first_naming_the_option(capsys, no_engine, argv, message):
    assert message in _error(capsys, argv)


def test_bad_option_combinations_and_files_fail_before_any_work(tmp_path, capsys, no_engine):
    out = ["--out", str(tmp_path / "x.h5")]
    for steps in ("1500", "500"):
        assert f"--steps ({steps}) must be a multiple of --sample-every (1000)" in _error(
            capsys, ["chute", "--steps", steps, *out])
    assert "--sample-every (1000) must be a multiple of --profile-every (300)" in _error(
        capsys, ["chute", "--profile-every", "300", *out])
    assert "--snapshot-every (1500)" in _error(capsys, ["chute", "--snapshot-every", "1500", *out])
    for option in ("--mu", "--k-t", "--gamma-t"):
        assert f"{option} has no effect with --frictionless" in _error(
            capsys, ["collide", "--frictionless", option, "1"])
    missing = tmp_path / "no" / "such" / "dir"
    assert f"directory {missing} does not exist" in _error(capsys, ["chute", "--out", str(missing / "x.h5")])
    (tmp_path / "taken.h5").write_bytes(b"keep me")
    assert "exists: pass --overwrite" in _error(capsys, ["sweep", "--out", str(tmp_path / "taken.h5")])
    assert (tmp_path / "taken.h5").read_bytes() == b"keep me"
    assert "--compensated-positions has no effect with --float64" in _error(
        capsys, ["sweep", "--compensated-positions", "--float64", *out])
    # the time-step refusal, from the chute's own check, also before the pile is built
    assert "dt = 1 tau is 201 contact times" in _error(capsys, ["chute", "--dt", "1", *out])
    assert "gamma_n dt" in _error(capsys, ["chute", "--gamma-n", "4000", "--dt", "2e-4", *out])
    # --overwrite passes the file check (the next check then refuses the time step)
    assert "contact times" in _error(capsys, ["chute", "--dt", "1", "--overwrite", "--out", str(tmp_path / "taken.h5")])
    assert not os.path.exists(tmp_path / "x.h5")


def test_run_files_that_cannot_be_read_fail_in_one_line(tmp_path, capsys, no_engine):
    (tmp_path / "text.h5").write_text("not hdf5\n")
    for argv, what in ((["plot", str(tmp_path / "none.h5")], "no such file"),
                       (["plot", str(tmp_path / "text.h5")], "not an HDF5 file"),
                       (["chute", "--resume", str(tmp_path / "none.h5")], "no such file"),
                       (["sweep", "--resume", str(tmp_path / "text.h5")], "not an HDF5 file"),
                       (["chute", "--resume", FIXTURE], "not a jaxdem chute or sweep run file (job = 'steady_chute')"),
                       (["plot", str(tmp_path)], "not a file")):
        line = _error(capsys, argv)
        assert what in line and "Traceback" not in line, line


def test_resume_refuses_options_it_cannot_apply(tmp_path, capsys, no_engine):
    """A resumed run has its file's settings: any other option typed (whatever its value,
    defaults and abbreviations included) is refused by name before the file is read;
    the options a resume does apply pass on to the file check."""
    missing = str(tmp_path / "none.h5")
    line = _error(capsys, ["chute", "--resume", missing, "--theta", "25", "--ste", "1000", "--json"])
    assert line == (f"jaxdem chute: error: --resume continues {missing} with the settings stored in it: --theta, "
                    "--steps cannot apply (drop them, or start a new run without --resume); only --json, --quiet, "
                    "--plot apply")
    assert "--base cannot apply (drop it" in _error(capsys, ["sweep", "--base", "rough", "--resume", missing])
    assert "--float64 cannot apply" in _error(capsys, ["sweep", f"--resume={missing}", "--float64"])
    line = _error(capsys, ["sweep", "--resume", missing, "--json", "--quiet", "--plot", "--devices", "1"])
    assert line.endswith("no such file"), line


def test_help_version_and_defaults(capsys):
    assert main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"jaxdem {__import__('jaxdem').__version__}"
    assert main(["chute", "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    for shown in ("--sample-every SAMPLE_EVERY steps per chunk and per series sample (default: 1000)",
                  "(default: 24)", "--k-n K_N normal stiffness (mg/d), > 0 (default: 2e5)",
                  "--settle-steps SETTLE_STEPS", "(default: 100000)", "--overwrite", "--frictionless"):
        assert shown in text, shown
    # one seed option on sweep, two spellings; negative values parse
    assert build_parser().parse_args(["sweep", "--seed", "3"]).seeds == [3]
    assert build_parser().parse_args(["sweep", "--seeds", "0,2"]).seeds == [0, 2]
    assert build_parser().parse_args(["collide", "--v-tangential", "-0.5", "--omega", "-2e1"]).omega == -20.0
    assert build_parser().parse_args(["sweep", "--theta", "20:26:4"]).thetas == [20.0, 22.0, 24.0, 26.0]


FAST = """
import json, sys, time
from jaxdem.app.cli import main
t0 = time.perf_counter()
codes = [main(argv) for argv in (["--help"], ["chute", "--help"], ["--version"], ["chute", "--mu", "-1"],
                                 ["sweep", "--theta", "20,95"], ["chute", "--steps", "1500"],
                                 ["chute", "--out", "/no/such/dir/x.h5"], ["collide", "--frictionless", "--mu", "1"],
                                 ["calibrate", "--help"], ["calibrate", "restitution", "--target-e", "1.5"],
                                 ["calibrate", "impacts", "--data", "/no/such/t.csv", "--fit", "mu"],
                                 ["plot", "/no/such/run.h5"])]
seconds = time.perf_counter() - t0
engine = sorted(m for m in ("jax", "jax_md", "jaxdem.scenes.chute", "jaxdem.engine.rollout") if m in sys.modules)
import jaxdem
print(json.dumps(dict(codes=codes, engine=engine, seconds=seconds, dir="Scene" in dir(jaxdem))), file=sys.stderr)
"""


def test_help_and_argument_errors_do_not_import_the_engine():
    """`jaxdem --help` and argument errors never import jax (a real command's import
    costs seconds: README); `import jaxdem` is lazy and its names resolve on use."""
    p = subprocess.run([sys.executable, "-c", FAST], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    got = json.loads(p.stderr.strip().splitlines()[-1])
    assert got["codes"] == [0, 0, 0, 2, 2, 2, 2, 2, 0, 2, 2, 2] and got["engine"] == [] and got["dir"], got
    import jaxdem as jd
    from jaxdem import analysis, io, params, scene, state  # noqa: F401  (sub-packages import as before)
    from jaxdem.engine import integrate, rollout as simulate
    from jaxdem.scenes import chute, collision  # noqa: F401
    for name, module in (("Scene", scene), ("PlaneWall", scene), ("make_params", params), ("Params", params),
                         ("NormalParams", params), ("TangentialParams", params), ("State", state),
                         ("init_state", simulate), ("initial_forces", simulate), ("run", simulate),
                         ("rollout", simulate), ("stack_states", simulate), ("step", integrate)):
        assert getattr(jd, name) is getattr(module, name), name
    with pytest.raises(AttributeError, match="no attribute 'Sceen'"):
        _ = jd.Sceen


def test_the_command_caches_its_compiled_programs(tmp_path, monkeypatch):
    """A `jaxdem` process writes its compiled programs to jax's persistent cache under
    $XDG_CACHE_HOME/jaxdem (the tests' own JAX_COMPILATION_CACHE_DIR removed here); jax's own
    settings, where given, are left as they are."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_COMPILATION_CACHE", "JAX_PERSISTENT"))}
    p = subprocess.run([sys.executable, "-m", "jaxdem.app.cli", "collide", "--json"], capture_output=True, text=True,
                       env=dict(env, XDG_CACHE_HOME=str(tmp_path)), timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    assert json.loads(p.stdout.strip().splitlines()[-1])["separated"]
    entries = list((tmp_path / "jaxdem" / "jax-compilation").iterdir())
    assert len(entries) >= 10, entries  # the engine's programs, jax-md's import-time ones
    from jaxdem.app import cli
    monkeypatch.delitem(sys.modules, "jax")  # as in a process that has not imported jax
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path / "mine"))
    monkeypatch.setenv("JAX_COMPILATION_CACHE_MAX_SIZE", "-1")
    monkeypatch.setenv("JAX_ENABLE_COMPILATION_CACHE", "false")
    cli._persistent_compile_cache()
    assert os.environ["JAX_COMPILATION_CACHE_DIR"] == str(tmp_path / "mine")
    assert os.environ["JAX_COMPILATION_CACHE_MAX_SIZE"] == "-1"
    assert os.environ["JAX_ENABLE_COMPILATION_CACHE"] == "false"


def test_dt_warning_is_one_line(capsys):
    assert main(["collide", "--dt", "4e-4", "--json"]) == 0
    captured = capsys.readouterr()
    err = captured.err.strip().splitlines()
    assert err == [err[0]] and err[0].startswith("jaxdem collide: warning: dt = 0.0004 tau is more than t_c/20"), err
    assert "UserWarning" not in captured.err and "warn(" not in captured.err
    assert json.loads(captured.out.splitlines()[-1])["friction"] is True


def test_friction_is_asked_for_not_inferred_from_mu(monkeypatch):
    """collide / chute: friction on unless asked off; mu = 0 is a frictional scene
    without sliding resistance; a bad mu is refused in either scene."""
    assert C.collision_setup(mu=0.0).scene.friction
    assert not C.collision_setup(friction=False).scene.friction
    for mu in (-1.0, float("nan")):
        for friction in (True, False):
            with pytest.raises(ValueError, match="mu must be"):
                C.collision_setup(mu=mu, friction=friction)
    scenes = []

    class Built(Exception):
        pass

    def stop(scene, *args, **kwargs):
        scenes.append(scene)
        raise Built
    monkeypatch.setattr(CH, "init_state", stop)  # the ordered base settles nothing before it
    config = CH.ChuteConfig(lx=4.0, ly=4.0, height=3.0, base="ordered")
    for kw, friction in ((dict(mu=0.0), True), (dict(mu=0.0, friction=False), False), (dict(), True)):
        with pytest.raises(Built):
            CH.build(config, **kw)
        assert scenes[-1].friction is friction
    for bad, match in ((dict(k_n=-1.0), "k_n must be"), (dict(mu=-1.0, friction=False), "mu must be"),
                       (dict(dt=1.0), "dt = 1 tau"), (dict(settle_steps=-1), "settle_steps")):
        with pytest.raises(ValueError, match=match):
            CH.build(config, **bad)  # refused before the base is built or any grain placed
    assert len(scenes) == 3


@pytest.fixture(scope="module")
def one_chunk_run(tmp_path_factory):
    """`jaxdem chute --json --plot` of a tiny pile with cut-short settling and one chunk
    (--steps = --sample-every), with progress bars; then `--resume` of the finished file
    (text output). Returns (out dir, exit statuses, stdout lines, stderr)."""
    import contextlib
    import io as text_io
    out = tmp_path_factory.mktemp("run")
    stdout, stderr = text_io.StringIO(), text_io.StringIO()
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        codes = [main(["chute", *TINY, "--settle-steps", "2000", "--steps", "500", "--plot", "--json",
                       "--out", str(out / "run.h5")]),
                 main(["chute", "--resume", str(out / "run.h5")])]
    return out, codes, stdout.getvalue().splitlines(), stderr.getvalue()


def test_one_chunk_run_reports_what_it_has(one_chunk_run):
    out, codes, stdout, stderr = one_chunk_run
    assert codes == [0, 0]
    summary = json.loads(stdout[0])
    assert summary["settled"] is False and summary["particle_steps_per_s"] is None
    assert summary["regime"] == "transient" and summary["regime_reason"]
    for path in [summary["out"], *summary["figures"]]:  # every path absolute
        assert os.path.isabs(path) and os.path.exists(path), path
    text = stdout[1]  # the text report of the same summary (from the finished file)
    assert "particle-steps/s not measured (one chunk: it includes compilation)" in text, text
    assert "regime transient (" in text and "np.float64" not in "\n".join(stdout) + stderr
    assert "settling" in stderr  # the settling phase's progress bar
    warning = [line for line in stderr.splitlines() if "warning:" in line]
    assert len(warning) == 1 and "the pile did not settle in 2000 steps" in warning[0], warning
    assert "x the settled threshold" in warning[0] and "its top is at" in warning[0]


def test_resume_of_a_finished_run_is_a_no_op(one_chunk_run, capsys):
    out, _, stdout, stderr = one_chunk_run
    assert "is a finished run; nothing to resume" in stderr
    path = out / "run.h5"
    before = path.read_bytes()
    assert main(["sweep", "--resume", str(path), "--json", "--quiet"]) == 0
    again = json.loads(capsys.readouterr().out.splitlines()[-1])
    assert path.read_bytes() == before  # not rewritten
    assert again == {k: v for k, v in json.loads(stdout[0]).items() if k != "figures"}


def test_truncated_run_file_is_refused_and_kept(one_chunk_run, tmp_path, capsys):
    out, *_ = one_chunk_run
    data = (out / "run.h5").read_bytes()
    cut = tmp_path / "cut.h5"
    cut.write_bytes(data[: len(data) // 2])
    for argv in (["plot", str(cut)], ["chute", "--resume", str(cut)]):
        line = _error(capsys, argv)
        assert str(cut) in line and "truncated or corrupt" in line, line
    assert cut.read_bytes() == data[: len(data) // 2]  # --resume never wrote to it


def test_profiles_plot_has_a_title_and_skips_empty_slabs(one_chunk_run, monkeypatch):
    """The profiles figure: titled with theta, h, regime and averaging window; v_x and
    the stress ratio drawn only for slabs grains visited (not as 0 above the pile)."""
    import matplotlib.figure
    from jaxdem import io
    from jaxdem.app.plot import plot_file
    out, *_ = one_chunk_run
    saved = {}
    original = matplotlib.figure.Figure.savefig
    def savefig(self, path, **kw):
        saved[os.path.basename(path)] = self
        return original(self, path, **kw)
    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", savefig)
    plot_file(str(out / "run.h5"), str(out / "figs"))
    run = io.read_run(out / "run.h5")
    fig = saved["run_profiles.png"]
    h = run["summary"]["h"]
    assert fig._suptitle.get_text() == (f"theta = 24 deg, h = {h:.3g} d: transient; "
                                        "profiles averaged over t = 0-0.05 tau")
    filled = run["final"]["count"] > 0
    assert not filled.all()  # the box holds empty slabs above the pile
    vx, ratio = fig.axes[1].lines[0], fig.axes[2].lines[0]
    np.testing.assert_array_equal(vx.get_ydata(), run["final"]["z"][filled])
    np.testing.assert_array_equal(ratio.get_ydata(), run["final"]["z"][filled])


def test_commands_from_entry_points(monkeypatch, capsys):
    """Installed packages add commands through entry points of group "jaxdem.commands"
    (a function of the subparsers); their ValueErrors are one-line errors too."""
    import importlib.metadata

    def hello(args):
        if args.fail:
            raise ValueError("--fail was given")
        print("hello ran")

    def register(subparsers):
        c = subparsers.add_parser("hello", help="a command from another package")
        c.add_argument("--fail", action="store_true")
        c.set_defaults(func=hello)

    class Entry:
        def load(self):
            return register
    monkeypatch.setattr(importlib.metadata, "entry_points",
                        lambda group: [Entry()] if group == "jaxdem.commands" else [])
    assert main(["hello"]) == 0 and "hello ran" in capsys.readouterr().out
    assert _error(capsys, ["hello", "--fail"]) == "jaxdem hello: error: --fail was given"
