"""PNG figures of a chute run or sweep file (matplotlib, Agg backend).

Run: profiles of phi and v_x with the Bagnold fit, the stress ratio -sigma_xz/sigma_zz
against depth (with tan theta), titled with theta, h, the regime and the averaging
window (slabs no grain visited are not drawn); kinetic energy and mean velocity
against time.
Sweep: steady mean velocity against theta with the regimes marked.
"""
from __future__ import annotations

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


def plot_file(path, out_dir=None):
    """Writes the figures of run/sweep file `path` next to it (or in `out_dir`).
    Returns the list of PNG paths."""
    run = io.read_run(path)
    summary = run.get("summary", {})
    final = run.get("final")
    stem = os.path.join(out_dir or os.path.dirname(os.path.abspath(path)), os.path.splitext(os.path.basename(path))[0])
    if out_dir:
        os.makedirs(out_dir, exist_ok=True)
    plt = pyplot()
    written = []
    sweep = isinstance(summary.get("theta"), list)

    def save(fig, name):
        p = f"{stem}_{name}.png"
        fig.tight_layout()
        fig.savefig(p, dpi=120)
        plt.close(fig)
        written.append(p)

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
