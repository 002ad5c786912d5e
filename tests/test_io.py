"""Run files (round trips, interruption, bit-exact restart) and LAMMPS / XYZ export."""
import os
import shutil
import signal
import subprocess
import sys
import textwrap

import h5py
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxdem as jd
from jaxdem import io


def gas(method="cell", dtype=jnp.float64, seed=0, compensated=False):
    """48 frictional, rotating grains on a jittered lattice in a periodic 6^3 box with
    random velocities (~2 d/tau): many contacts and neighbour rebuilds in 1 tau."""
    scene = jd.Scene(box=(6.0, 6.0, 6.0), boundary="periodic", neighbor_method=method, skin=0.1,
                     compensated_positions=compensated)
    params = jd.make_params(scene, k_n=2e3, gamma_n=5.0, mu=0.5, dt=1e-3, gravity=(0.0, 0.0, 0.0), dtype=dtype)
    rng = np.random.default_rng(seed)
    lattice = np.stack(np.meshgrid(np.arange(4), np.arange(4), np.arange(3), indexing="ij"), -1).reshape(-1, 3)
    x = (lattice + 0.5) * np.array([1.5, 1.5, 2.0]) + rng.uniform(-0.2, 0.2, lattice.shape)
    frozen = np.arange(len(x)) < 2
    state = jd.init_state(scene, params, x, 0.5, velocity=rng.normal(0.0, 2.0, x.shape),
                          angular_velocity=rng.normal(0.0, 1.0, x.shape), frozen=frozen, dtype=dtype)
    return scene, params, state


def tilted_scene():
    th = np.radians(27.0)
    return jd.Scene(box=(8.0, 4.0, 12.0), walls=(jd.PlaneWall((0.0, 0.0, 1.0)),
                                                 jd.PlaneWall((np.sin(th), 0.3, np.cos(th)))))


def test_scene_and_params_json_round_trip():
    scene = tilted_scene()
    assert io.scene_from_json(io.scene_to_json(scene)) == scene
    assert hash(io.scene_from_json(io.scene_to_json(scene))) == hash(scene)
    for dtype in (jnp.float64, jnp.float32):
        params = jd.make_params(scene, k_n=1.234567891e5, mu=0.3, gravity=(0.4, 0.0, -0.9),
                                wall_offset=(0.0, 1.1), dtype=dtype)
        back = io.params_from_json(io.params_to_json(params))
        assert jax.tree.structure(back) == jax.tree.structure(params)
        for a, b in zip(jax.tree.leaves(back), jax.tree.leaves(params)):
            assert a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b)
    frictionless = jd.Scene(friction=False)
    back = io.params_from_json(io.params_to_json(jd.make_params(frictionless)))
    assert back.tangential is None and back.wall_offset.shape == (0,)
    no_dashpot = jd.Scene(tangential_damping=False)
    assert io.scene_from_json(io.scene_to_json(no_dashpot)) == no_dashpot
    params = jd.make_params(no_dashpot, mu=0.3)
    back = io.params_from_json(io.params_to_json(params))
    assert back.tangential.gamma_t is None and jax.tree.structure(back) == jax.tree.structure(params)


def test_series_profiles_snapshots_round_trip(tmp_path):
    scene, params, state = gas()
    rng = np.random.default_rng(1)
    chunks = [{"time": rng.random(5), "kinetic_energy": rng.random(5), "mean_v": rng.random((5, 3))}
              for _ in range(3)]
    z = np.linspace(0.5, 5.5, 6)
    windows = [{"z": z, "phi": rng.random(6), "vx": rng.random(6)} for _ in range(2)]
    path = tmp_path / "run.h5"
    with io.RunFile(path, scene, params, meta={"theta": 24.5, "height": 20, "seed": 3}) as rf:
        for c in chunks:
            rf.append_series(c, units={"mean_v": "d/tau"})
        for w in windows:
            rf.append_profiles(w)
        rf.write_snapshot(state, time=0.0)
        later = state.replace(step=state.step + 7, position=state.position + 0.25)
        rf.write_snapshot(later, time=0.007)
    run = io.read_run(path)
    assert run["scene"] == scene and io.params_to_json(run["params"]) == io.params_to_json(params)
    assert run["meta"] == {"theta": 24.5, "height": 20, "seed": 3}
    for k in chunks[0]:
        np.testing.assert_array_equal(run["series"][k], np.concatenate([c[k] for c in chunks]))
    np.testing.assert_array_equal(run["profiles"]["z"], z)
    for k in ("phi", "vx"):
        np.testing.assert_array_equal(run["profiles"][k], np.stack([w[k] for w in windows]))
    assert run["units"] == {"series/time": "tau", "series/kinetic_energy": "mgd", "series/mean_v": "d/tau",
                            "profiles/z": "d", "profiles/phi": "1", "profiles/vx": "d/tau"}
    assert sorted(run["snapshots"]) == [0, 7]
    snap = run["snapshots"][7]
    assert snap["time"] == 0.007
    for k in ("position", "velocity", "angular_velocity", "radius", "mass", "frozen"):
        np.testing.assert_array_equal(snap[k], np.asarray(getattr(later, k)))
    # appending to the run later continues every series
    with io.RunFile(path, mode="a") as rf:
        rf.append_series(chunks[0])
        with pytest.raises(ValueError, match="keys"):
            rf.append_series({"time": np.zeros(2)})
        with pytest.raises(ValueError, match="z differs"):
            rf.append_profiles({"z": z + 1, "phi": z, "vx": z})
    assert len(io.read_run(path)["series"]["time"]) == 20
    with pytest.raises(ValueError, match="scene differs"):
        io.RunFile(path, jd.Scene(), mode="a")
    with pytest.raises(ValueError, match="no units"):
        with io.RunFile(tmp_path / "u.h5", scene, params) as rf:
            rf.append_series({"mystery": np.zeros(3)})


@pytest.mark.parametrize("method,dtype,compensated", [
    pytest.param("cell", jnp.float64, False, marks=pytest.mark.slow), ("all_pairs", jnp.float64, False),
    pytest.param("cell", jnp.float32, False, marks=pytest.mark.slow), ("all_pairs", jnp.float32, True)])
def test_checkpoint_restart_is_bit_exact(tmp_path, method, dtype, compensated):
    scene, params, state = gas(method, dtype, compensated=compensated)
    n = 500
    full, refs, _ = jd.run(scene, params, state, 2 * n, chunk=n, observe=lambda s: s.neighbor.reference_position)
    half, _, _ = jd.run(scene, params, state, n, chunk=n)
    rebuilds = np.sum(np.any(np.diff(np.asarray(refs)[n:], axis=0) != 0, axis=(1, 2)))
    assert rebuilds >= 5, rebuilds                        # the second chunk rebuilds the list
    assert float(jnp.abs(half.history).max()) > 1e-3       # live tangential springs are saved
    path = tmp_path / "ck.h5"
    with io.RunFile(path, scene, params) as rf:
        rf.write_checkpoint(half.replace(position=half.position + 1.0))  # replaced by the next write
        rf.write_checkpoint(half)
    scene2, params2, restored = io.load_checkpoint(path)
    assert scene2 == scene
    assert jax.tree.structure(restored) == jax.tree.structure(half)
    for a, b in zip(jax.tree.leaves(restored), jax.tree.leaves(half)):
        assert a.dtype == b.dtype and np.array_equal(a, b)
    end, _, _ = jd.run(scene2, params2, restored, n, chunk=n)
    assert (restored.position_residual is not None) == compensated
    for k in ("position", "velocity", "angular_velocity", "history", "force", "torque", "force_prev", "step",
              "position_residual"):
        assert np.array_equal(np.asarray(getattr(end, k)), np.asarray(getattr(full, k))), k  # bit-exact
    np.testing.assert_array_equal(end.neighbor.idx, full.neighbor.idx)
    # Control: the same restart with force_prev re-initialised from the current force
    # (what rebuilding the state with init_state/initial_forces would give) drifts.
    naive = restored.replace(force_prev=jnp.stack([restored.force, restored.force]))
    other, _, _ = jd.run(scene, params, naive, n, chunk=n)
    assert not np.array_equal(np.asarray(other.position), np.asarray(full.position))

def test_slot_count_is_rounded_and_a_checkpoint_keeps_its_own(tmp_path):
    """`allocate` rounds the slot count K up to a multiple of `SLOT_MULTIPLE` (the SIMD
    width the per-slot kernels are vectorized at); a checkpoint of a list with another K
    (one written before the rounding) is restored with its own K and resumes bit for
    bit against the run that never stopped."""
    from jaxdem.engine import neighbors as nb
    scene, params, state = gas("cell")
    n_part, k = state.neighbor.idx.shape
    assert k % nb.SLOT_MULTIPLE == 0 and k < n_part, k
    exact = nb.allocate(scene, state.position, extra_capacity=5, slot_multiple=1)  # room for the run
    assert exact.idx.shape[1] % nb.SLOT_MULTIPLE != 0, exact.idx.shape  # a K the rounding would not give
    old = state.replace(neighbor=exact, history=nb.remap_history(state.neighbor.idx, exact.idx, state.history))
    n = 300
    full, _, _ = jd.run(scene, params, old, 2 * n, chunk=n)
    half, _, _ = jd.run(scene, params, old, n, chunk=n)
    assert half.neighbor.idx.shape[1] == exact.idx.shape[1]  # no growth: the test keeps the old K throughout
    path = tmp_path / "ck.h5"
    with io.RunFile(path, scene, params) as rf:
        rf.write_checkpoint(half)
    _, _, restored = io.load_checkpoint(path)
    assert restored.neighbor.idx.shape == half.neighbor.idx.shape
    end, _, _ = jd.run(scene, params, restored, n, chunk=n)
    for name in ("position", "velocity", "angular_velocity", "history"):
        assert np.array_equal(np.asarray(getattr(end, name)), np.asarray(getattr(full, name))), name


def test_keyboard_interrupt_keeps_completed_chunks(tmp_path, monkeypatch):
    scene, params, state = gas("all_pairs")
    path = tmp_path / "run.h5"
    chunk = lambda i: {"time": np.arange(3.0) + 3 * i, "kinetic_energy": np.ones(3)}
    with pytest.raises(KeyboardInterrupt):
        with io.RunFile(path, scene, params) as rf:
            rf.append_series(chunk(0))
            rf.append_series(chunk(1))
            rf.write_checkpoint(state)
            original = h5py.Dataset.__setitem__
            calls = []

            def interrupted(self, key, value):  # Ctrl-C in the middle of the third chunk
                calls.append(key)
                if len(calls) == 2:
                    raise KeyboardInterrupt
                original(self, key, value)

            monkeypatch.setattr(h5py.Dataset, "__setitem__", interrupted)
            rf.append_series(chunk(2))
    monkeypatch.undo()
    assert len(calls) == 2  # the first key of chunk 3 was written, the second not
    run = io.read_run(path)
    np.testing.assert_array_equal(run["series"]["time"], np.arange(6.0))
    assert len(run["series"]["kinetic_energy"]) == 6
    with io.RunFile(path, mode="a") as rf:  # the torn rows are overwritten on resume
        rf.append_series(chunk(2))
    np.testing.assert_array_equal(io.read_run(path)["series"]["time"], np.arange(9.0))
    assert np.array_equal(io.load_checkpoint(path)[2].position, state.position)

    # Ctrl-C while a new checkpoint is written: the old one loads; after it was written
    # but before the rename: the new one loads.
    def interrupt(*args, **kwargs):
        raise KeyboardInterrupt

    for method, step in (("create_dataset", int(state.step)), ("move", int(state.step) + 5)):
        with io.RunFile(path, mode="a") as rf:
            monkeypatch.setattr(h5py.Group, method, interrupt)
            with pytest.raises(KeyboardInterrupt):
                rf.write_checkpoint(state.replace(step=state.step + 5))
        monkeypatch.undo()
        assert int(io.load_checkpoint(path)[2].step) == step

CHILD = """
import sys, time
import numpy as np
import jaxdem as jd
from jaxdem import io
scene = jd.Scene(box=(6.0, 6.0, 6.0), boundary="periodic")
with io.RunFile(sys.argv[1], scene, jd.make_params(scene)) as rf:
    for i in range(3):
        rf.append_series({"time": np.arange(4.0) + 4 * i})
        if i == 1:
            print("flushed", flush=True)
            time.sleep(60)
"""


def test_sigkill_after_flush_keeps_chunks(tmp_path):
    path = tmp_path / "run.h5"
    proc = subprocess.Popen([sys.executable, "-c", textwrap.dedent(CHILD), str(path)],
                            stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "flushed"
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    np.testing.assert_array_equal(io.read_run(path)["series"]["time"], np.arange(8.0))


def test_lammps_dump_and_extxyz(tmp_path):
    scene, params, state = gas()
    state = state.replace(step=state.step + 12)
    dump = tmp_path / "a.dump"
    io.write_lammps_dump(dump, state, scene)
    io.write_lammps_dump(dump, state.replace(position=state.position * 0.5), scene, step=20, append=True)
    frames = io.read_lammps_dump(dump)  # the round trip is exact: repr() floats
    assert [f["step"] for f in frames] == [12, 20]
    frame = frames[0]
    assert frame["boundary"] == ["pp", "pp", "pp"]
    np.testing.assert_array_equal(frame["box"], [[0, 6], [0, 6], [0, 6]])
    n = state.n_particles
    np.testing.assert_array_equal(frame["id"], np.arange(1, n + 1))
    np.testing.assert_array_equal(frame["type"], np.where(state.frozen, 2, 1))
    np.testing.assert_array_equal(frame["radius"], state.radius)
    for names, value in (("x y z", state.position), ("vx vy vz", state.velocity),
                         ("omegax omegay omegaz", state.angular_velocity)):
        np.testing.assert_array_equal(np.stack([frame[k] for k in names.split()], -1), value)
    np.testing.assert_array_equal(frames[1]["x"], np.asarray(state.position)[:, 0] * 0.5)

    xyz = tmp_path / "a.xyz"
    io.write_extxyz(xyz, state, scene)
    io.write_extxyz(xyz, state.replace(position=state.position * 0.5), scene, append=True)
    lines = open(xyz).read().splitlines()
    assert lines[0] == str(n) and len(lines) == 2 * (n + 2)
    assert 'Lattice="6.0 0 0 0 6.0 0 0 0 6.0"' in lines[1] and 'pbc="T T T"' in lines[1]
    assert "Properties=species:S:1:pos:R:3:velo:R:3:radius:R:1:omega:R:3" in lines[1]
    table = np.array([line.split() for line in lines[2:n + 2]])
    np.testing.assert_array_equal(table[:, 0], np.where(state.frozen, "He", "H"))
    values = table[:, 1:].astype(float)
    np.testing.assert_array_equal(values[:, 0:3], state.position)
    np.testing.assert_array_equal(values[:, 3:6], state.velocity)
    np.testing.assert_array_equal(values[:, 6], state.radius)
    np.testing.assert_array_equal(values[:, 7:10], state.angular_velocity)
    second = np.array([line.split()[1:4] for line in lines[n + 4:]], float)
    np.testing.assert_array_equal(second, state.position * 0.5)


def chute_state():
    """Frictionless x,y-periodic slab with grains above and below the scene's z extent."""
    scene = jd.Scene(box=(5.0, 5.0, 4.0), boundary="periodic_xy", friction=False)
    params = jd.make_params(scene)
    rng = np.random.default_rng(2)
    g = np.stack(np.meshgrid(np.arange(4), np.arange(4), np.arange(5), indexing="ij"), -1).reshape(-1, 3)
    x = (g + 0.5) * 1.25 + rng.uniform(-0.1, 0.1, g.shape) - np.array([0.0, 0.0, 1.0])
    radius = rng.uniform(0.4, 0.5, len(x))
    state = jd.init_state(scene, params, x, radius, mass=rng.uniform(0.5, 1.5, len(x)),
                          velocity=rng.normal(size=x.shape), frozen=x[:, 2] < 0.5)
    return scene, state


def test_lammps_data_file_round_trip_and_lammps(tmp_path):
    """write_lammps_data -> read_lammps_data gives the state back (positions, velocities,
    radii exactly; masses through the density to round-off); LAMMPS reads the file to the
    same numbers, and a data file LAMMPS writes (`write_data`) reads back to them."""
    scene, state = chute_state()
    x, r = np.asarray(state.position), np.asarray(state.radius)
    assert x[:, 2].min() - r.min() < 0 and x[:, 2].max() > scene.box[2]  # outside the z extent
    path = tmp_path / "in.data"
    io.write_lammps_data(path, state, scene)
    data = io.read_lammps_data(path)
    np.testing.assert_array_equal(data["box"][:2], [[0, 5], [0, 5]])
    assert np.all(x[:, 2] - r >= data["box"][2, 0]) and np.all(x[:, 2] + r <= data["box"][2, 1])
    np.testing.assert_array_equal(data["id"], np.arange(1, len(x) + 1))
    np.testing.assert_array_equal(data["type"], np.where(state.frozen, 2, 1))
    np.testing.assert_array_equal(data["radius"], r)
    np.testing.assert_allclose(data["mass"], state.mass, rtol=1e-15)  # through the density: f64 round-off
    np.testing.assert_array_equal(data["position"], x)
    np.testing.assert_array_equal(data["velocity"], state.velocity)
    np.testing.assert_array_equal(data["angular_velocity"], 0.0)  # frictionless: no spin

    if not shutil.which("lmp"):
        pytest.skip("LAMMPS (lmp) not installed")
    (tmp_path / "in.lmp").write_text(textwrap.dedent("""\
        units lj
        atom_style sphere
        boundary p p f
        read_data in.data
        write_dump all custom out.dump id type x y z vx vy vz mass radius modify sort id format float %.17g
        write_data out.data
        run 0
        """))
    subprocess.run(["lmp", "-in", "in.lmp", "-log", "none", "-screen", "none"], cwd=tmp_path, check=True,
                   timeout=60)
    (frame,) = io.read_lammps_dump(tmp_path / "out.dump")
    np.testing.assert_array_equal(frame["id"], np.arange(1, len(x) + 1))
    np.testing.assert_array_equal(np.stack([frame[k] for k in "xyz"], -1), x)  # %.17g: exact
    np.testing.assert_array_equal(np.stack([frame[k] for k in ("vx", "vy", "vz")], -1), state.velocity)
    np.testing.assert_allclose(frame["mass"], state.mass, rtol=1e-15)  # LAMMPS recomputes it from density
    np.testing.assert_array_equal(frame["radius"], r)
    written = io.read_lammps_data(tmp_path / "out.data")  # LAMMPS's own writer (image flags, its precision)
    np.testing.assert_array_equal(written["id"], data["id"])
    np.testing.assert_array_equal(written["type"], data["type"])
    np.testing.assert_array_equal(written["image"][:, 2], 0)
    np.testing.assert_allclose(written["position"], x, rtol=0, atol=1e-12)
    np.testing.assert_allclose(written["velocity"], state.velocity, rtol=1e-12)
    np.testing.assert_allclose(written["mass"], state.mass, rtol=1e-12)
    np.testing.assert_allclose(written["radius"], r, rtol=1e-12)


HEADER = "t\n\n1 atoms\n0 1 xlo xhi\n0 1 ylo yhi\n0 1 zlo zhi\n"


@pytest.mark.parametrize("text, line, message", [
    (HEADER.replace("1 atoms", "2 atoms") + "\nAtoms # sphere\n\n1 1 1 1 0.5 0.5 0.5\n", 10, "promises 2 atoms"),
    (HEADER + "\nAtoms # atomic\n\n1 1 0.5 0.5 0.5\n", 8, "only atom_style sphere"),
    (HEADER + "\nAtoms # sphere\n\n1 1 1 x 0.5 0.5 0.5\n", 10, "not a number"),
    (HEADER + "0 0 0 xy xz yz\n", 7, "triclinic"),
    (HEADER + "\nAtoms\n\n1 1 1 1 0.5 0.5\n", 10, "7 or 10 columns"),
    (HEADER + "\nAtoms\n\n1 1 0 1 0.5 0.5 0.5\n", 1, "diameter"),
])
def test_bad_lammps_data_files_are_refused_with_the_line(tmp_path, text, line, message):
    path = tmp_path / "bad.data"
    path.write_text(text)
    with pytest.raises(io.LammpsFormatError, match=f"bad.data:{line}: .*{message}"):
        io.read_lammps_data(path)


def test_bad_lammps_dump_is_refused_with_the_line(tmp_path):
    scene, params, state = gas()
    good = tmp_path / "a.dump"
    io.write_lammps_dump(good, state, scene)
    lines = good.read_text().splitlines()
    n = state.n_particles
    for edit, line, message in ((lambda ls: ls[:9 + n - 1], 9 + n - 1, "promises"),
                                (lambda ls: ls[:9] + ["1 2 x"] + ls[10:], 10, "not"),
                                (lambda ls: ["ITEM: NONSENSE"] + ls[1:], 1, "expected 'ITEM: TIMESTEP'")):
        bad = tmp_path / "bad.dump"
        bad.write_text("\n".join(edit(lines)) + "\n")
        with pytest.raises(io.LammpsFormatError, match=f"bad.dump:{line}: .*{message}"):
            io.read_lammps_dump(bad)
