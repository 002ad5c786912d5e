"""PNG figures of a run file (matplotlib, Agg backend).

Chute run: profiles of phi and v_x with the Bagnold fit, the stress ratio
-sigma_xz/sigma_zz against depth (with tan theta), titled with theta, h, the regime and
the averaging window (slabs no grain visited are not drawn); kinetic energy and mean
velocity against time.
Sweep: steady mean velocity against theta with the regimes marked.
Pack (`jaxdem pack`): P(z) with and without rattlers, g(r), P(f/<f>), P(zeta) (frictional)
and phi(z) in slabs of one diameter, from the stored state.
Discharge (`jaxdem discharge`): discharged mass against time, with the measured rate.
"""
from __future__ import annotations

import json
import os

import numpy as np

from .. import io

REGIME_STYLE = {"no_flow": ("s", "tab:gray"), "steady": ("o", "tab:blue"),
                "accelerating": ("^", "tab:red"), "transient": ("d", "tab:orange")}


def pyplot():
    """matplotlib.pyplot on the file-only Agg backend (imported on first plot)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _averaging_window(run):
    """'t0-t1' (tau): the part of the run the profiles average (`chute_run.run_chute`)."""
    meta = run["meta"]
    n_samples = int(meta["steps"]) // int(meta["sample_every"])
    first = int(np.floor(n_samples * (1.0 - float(meta.get("average_last", 0.5)))))
    tau = int(meta["sample_every"]) * float(run["params"].dt)
    return f"{first * tau:.4g}-{n_samples * tau:.4g}"


def _saver(path, out_dir, written):
    """save(fig, name): writes the figure as <out_dir or the file's folder>/<stem>_<name>.png."""
    stem = os.path.join(out_dir or os.path.dirname(os.path.abspath(path)), os.path.splitext(os.path.basename(path))[0])
    if out_dir:
        os.makedirs(out_dir, exist_ok=True)
    plt = pyplot()

    def save(fig, name):
        p = f"{stem}_{name}.png"
        fig.tight_layout()
        fig.savefig(p, dpi=120)
        plt.close(fig)
        written.append(p)
    return plt, save


def plot_file(path, out_dir=None):
    """Writes the figures of run file `path` next to it (or in `out_dir`). Returns the
    list of PNG paths."""
    run = io.read_run(path)
    job = run["meta"].get("job")
    if job == "pack":
        return _plot_pack(path, out_dir, run)
    if job == "discharge":
        return _plot_discharge(path, out_dir, run)
    summary = run.get("summary", {})
    final = run.get("final")
    written = []
    plt, save = _saver(path, out_dir, written)
    sweep = isinstance(summary.get("theta"), list)

    ser = run["series"]
    if "time" in ser:
        fig, ax = plt.subplots(1, 2, figsize=(9, 3.5))
        t = ser["time"]
        ke = ser["kinetic_energy"].reshape(len(t), -1)
        vx = ser["mean_vx"].reshape(len(t), -1)
        labels = [f"theta = {th:g}" for th in summary["theta"]] if sweep else [None]
        for b in range(ke.shape[1]):
            ax[0].semilogy(t, ke[:, b], label=labels[b])
            ax[1].plot(t, vx[:, b], label=labels[b])
        ax[0].set(xlabel="t (tau)", ylabel="kinetic energy per grain (mg d)")
        ax[1].set(xlabel="t (tau)", ylabel="<v_x> (d/tau)")
        if sweep:
            ax[1].legend(fontsize=6)
        save(fig, "energy")
    if final is not None and not sweep:
        z = np.asarray(final["z"])
        filled = np.asarray(final["count"]) > 0  # slabs no grain visited have no velocity or stress
        fig, ax = plt.subplots(1, 3, figsize=(11, 4.3), sharey=True)
        ax[0].plot(final["phi"], z, "k.-")
        ax[0].set(xlabel="phi", ylabel="z (d)")
        ax[1].plot(np.asarray(final["vx"])[filled], z[filled], "b.", label="simulation")
        h, a = summary.get("h"), summary.get("bagnold_A")
        if h and a is not None and np.isfinite(a):
            zz = np.linspace(0, h, 100)
            ax[1].plot(a * (h ** 1.5 - (h - zz) ** 1.5), zz, "r-",
                       label=f"Bagnold A = {a:.3g}, R^2 = {summary.get('bagnold_r2', float('nan')):.3f}")
        ax[1].set(xlabel="v_x (d/tau)")
        ax[1].legend(fontsize=7)
        ratio = np.asarray(final["stress_ratio"], float)
        ax[2].plot(ratio[filled], z[filled], "g.", label="-sigma_xz / sigma_zz")
        ax[2].axvline(np.tan(np.deg2rad(summary["theta"])), color="k", ls="--", label="tan theta")
        ax[2].set(xlabel="stress ratio", xlim=(0, 1))
        ax[2].legend(fontsize=7)
        if h:
            for x in ax:
                x.set_ylim(-1, h + 2)
        height = f"{h:.3g} d" if h else "not found"
        fig.suptitle(f"theta = {summary['theta']:g} deg, h = {height}: {summary['regime']}; "
                     f"profiles averaged over t = {_averaging_window(run)} tau", fontsize=10)
        save(fig, "profiles")
    if sweep:
        fig, ax = plt.subplots(figsize=(5, 4))
        th, v, reg = np.asarray(summary["theta"]), np.asarray(summary["mean_vx"]), summary["regime"]
        for name, (marker, color) in REGIME_STYLE.items():
            sel = np.asarray([r == name for r in reg])
            if sel.any():
                ax.plot(th[sel], v[sel], marker, color=color, label=name.replace("_", " "), ls="none")
        ax.set(xlabel="theta (deg)", ylabel="<v_x> (d/tau)")
        ax.legend()
        save(fig, "sweep")
    return written


def _plot_pack(path, out_dir, run):
    from .. import analysis as A
    from ..scenes.container import PackConfig
    scene, params, state = io.load_checkpoint(path)
    summary = run["summary"]
    net = A.contact_network(scene, params, state)
    frozen = np.asarray(state.frozen)
    co = A.coordination(net, frozen, k_min=int(summary["k_min"]))
    written = []
    plt, save = _saver(path, out_dir, written)
    fig, ax = plt.subplots(2, 3, figsize=(12, 7))
    z = np.arange(len(co["pz"]))
    ax[0, 0].bar(z, co["pz"] / max(co["pz"].sum(), 1), color="tab:blue", label="all mobile grains")
    kept = co["z"][~co["rattler"] & ~frozen]
    if len(kept):
        ax[0, 0].step(z, np.bincount(kept, minlength=len(z))[:len(z)] / len(kept), "k", where="mid",
                      label=f"without rattlers (k_min = {co['k_min']})")
    ax[0, 0].set(xlabel="contacts z", ylabel="P(z)", title=f"<z> = {co['z_mean']:.3f}, "
                 f"{co['z_mean_no_rattlers']:.3f} without rattlers")
    ax[0, 0].legend(fontsize=7)
    x = np.asarray(state.position)
    mobile = ~frozen
    top = float(x[mobile, 2].max())
    area = PackConfig(**json.loads(run["meta"]["config"])).area
    r, g = A.radial_distribution(x[mobile], scene.box, scene.periodic, r_max=4.0, dr=0.02,
                                 density=mobile.sum() / (area * max(top, 1.0)))
    ax[0, 1].plot(r, g, "k-")
    ax[0, 1].set(xlabel="r (d)", ylabel="g(r) (mean density: N over footprint x top)")
    f_n = np.concatenate([net["pair_fn"], net["wall_fn"]])
    if len(f_n) and f_n.mean() > 0:
        fc, pf = A.force_distribution(f_n)
        ax[0, 2].semilogy(fc, np.where(pf > 0, pf, np.nan), "b.-")
    ax[0, 2].set(xlabel="f / <f>", ylabel="P(f / <f>)", title=f"{len(f_n)} contacts (walls included)")
    if scene.friction and len(f_n):
        zeta, plastic = A.mobilisation(np.concatenate([net["pair_ft"], net["wall_ft"]]), f_n,
                                       float(params.tangential.mu))
        ax[1, 0].hist(np.clip(zeta[np.isfinite(zeta)], 0, 1.2), bins=48, range=(0, 1.2), density=True)
        ax[1, 0].set(title=f"plastic fraction (zeta > 1 - 1e-6) = {plastic:.3f}")
    else:
        ax[1, 0].text(0.5, 0.5, "frictionless: no mobilisation", ha="center", transform=ax[1, 0].transAxes)
    ax[1, 0].set(xlabel="zeta = |F_t| / (mu F_n)", ylabel="P(zeta)")
    edges = np.arange(0.0, np.ceil(top) + 1.0)
    phi = [A.slab_packing_fraction(x[mobile], np.asarray(state.radius)[mobile], lo, lo + 1.0, area)
           for lo in edges[:-1]]
    ax[1, 1].plot(phi, edges[:-1] + 0.5, "k.-")
    ax[1, 1].set(xlabel="phi (slabs of 1 d, over the footprint of the vertical walls)", ylabel="z (d)")
    ax[1, 2].axis("off")
    ax[1, 2].text(0, 0.9, "\n".join([f"{summary['n']} grains, {summary['container']}",
                                     f"phi (bulk) = {summary['phi']}" if summary.get("phi") is not None
                                     else "phi (bulk): pile too thin",
                                     "settled" if summary["settled"] else "NOT settled",
                                     summary["settled_reason"]]), fontsize=8, va="top", wrap=True)
    save(fig, "pack")
    return written


def _plot_discharge(path, out_dir, run):
    summary, ser = run["summary"], run["series"]
    written = []
    plt, save = _saver(path, out_dir, written)
    fig, ax = plt.subplots(figsize=(6, 4))
    t, m = ser["time"], ser["discharged_mass"]
    ax.plot(t, m, "k-", label=f"{summary['mode']}: {summary['n_discharged']} grains")
    rate = summary.get("mass_rate")
    if rate is not None and np.isfinite(rate):
        w = (t >= summary["rate_window"][0]) & (t <= summary["rate_window"][1])
        ax.plot(t[w], m[-1] + rate * (t[w] - t[-1]), "r--",
                label=f"W = {rate:.4g} +- {summary['mass_rate_sem']:.2g} m/tau")
    ax.set(xlabel="t since opening (tau)", ylabel="discharged mass (m)",
           title=f"orifice {summary['orifice']:g} d, silo {summary['diameter']:g} d, "
                 f"cone half-angle {summary['half_angle']:g} deg")
    ax.legend(fontsize=8)
    save(fig, "discharge")
    return written
