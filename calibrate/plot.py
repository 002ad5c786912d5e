"""PNG figures of a fit result (matplotlib, Agg): the loss per iteration, the fitted
curve against the data, and the loss with its gradient along each fitted parameter; for
a flow-rule fit, mean_vx against theta (data and fit) and the fitted coefficients and loss
per iteration.
`plot_result_file` is what `jaxdem plot` calls for a saved result (`jaxdem.plotters`
entry point); it returns None for files that are not fit results, having imported
nothing heavy (numpy, matplotlib and the engine only when it draws)."""
from __future__ import annotations

import json
import os

FORMAT = "jaxdem-calibration"  # the "format" key of a saved result

LABELS = {"e_n": "e_n", "t_c": "t_c (tau)", "max_overlap": "max overlap (d)",
          "rebound_angle_deg": "rebound angle (deg)", "vt_ratio": "v_t,out / v_t,in", "spin_out": "spin out (rad/tau)"}


def plot_result(result: dict, stem: str) -> list:
    """Writes stem_loss.png, stem_fit.png and (when the result holds loss profiles)
    stem_profile.png. Returns their paths."""
    import numpy as np

    from jaxdem.app.plot import pyplot
    plt = pyplot()
    written = []

    def save(fig, name):
        path = f"{stem}_{name}.png"
        fig.tight_layout()
        fig.savefig(path, dpi=120)
        plt.close(fig)
        written.append(path)

    fig, ax = plt.subplots(figsize=(4.5, 3.5))
    loss = np.asarray([np.nan if v is None else v for v in result["loss_history"]], float)
    ax.semilogy(np.arange(len(loss)), np.maximum(loss, 1e-300), "k.-")
    ax.set(xlabel="iterate", ylabel="loss  1/2 sum r^2",
           title=f"{result['optimizer']}: {'converged' if result['converged'] else 'not converged'}")
    save(fig, "loss")

    observables = list(result["measured"])
    curve = result.get("curve") or {}
    x_name = "v_normal" if result["kind"] == "restitution" else "incidence_deg"
    x_data = np.asarray(result["conditions"][x_name], float)
    fig, axes = plt.subplots(1, len(observables), figsize=(4.2 * len(observables), 3.6), squeeze=False)
    fitted = ", ".join(f"{k} = {v:.5g}" if v is not None else f"{k}: not identifiable"
                       for k, v in result["fitted"].items())
    for ax, k in zip(axes[0], observables):
        data = np.asarray([np.nan if v is None else v for v in result["measured"][k]], float)
        ax.plot(x_data, data, "ko", mfc="none", label="data")
        if k in curve:
            ax.plot(curve[x_name], curve[k], "r-", label="fit")
        ax.set(xlabel="impact speed (d/tau)" if x_name == "v_normal" else "incidence (deg from normal)",
               ylabel=LABELS[k])
        ax.legend(fontsize=7)
    fig.suptitle(fitted, fontsize=9)
    save(fig, "fit")

    profiles = result.get("profiles") or []
    if profiles:
        fig, axes = plt.subplots(2, len(profiles), figsize=(4.2 * len(profiles), 5.5), squeeze=False, sharex="col")
        for b, prof in enumerate(profiles):
            v = np.asarray(prof["value"])
            axes[0, b].plot(v, prof["loss"], "k-")
            axes[0, b].set(ylabel="loss", xscale="log", title=f"along {prof['name']} (others at the fit)")
            axes[1, b].plot(v, prof["grad"], "b-", label="jax.grad")
            axes[1, b].plot(v, prof["fd_grad"], "r:", label="finite differences")
            axes[1, b].axhline(0.0, color="0.6", lw=0.5)
            axes[1, b].set(xlabel=prof["name"], ylabel=f"dL/d ln {prof['name']}")
            axes[1, b].legend(fontsize=7)
            end = result["endpoint"][prof["name"]]
            for ax in axes[:, b]:
                ax.axvline(end, color="g", ls="--", lw=0.8)
        save(fig, "profile")
    return written


def read_result(path: str):
    """The fit result saved at `path`, or None if the file is not one."""
    if not path.endswith(".json") or not os.path.isfile(path):
        return None
    try:
        with open(path) as f:
            result = json.load(f)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    return result if isinstance(result, dict) and result.get("format") == FORMAT else None


def _flow_rule_summary(path: str):
    """The summary of a `jaxdem calibrate flow-rule` run file, None if `path` is not one;
    refuses one whose fit has not ended (nothing to draw yet)."""
    import h5py
    if not os.path.isfile(path) or not h5py.is_hdf5(path):
        return None
    from .fitfile import JOB
    try:
        with h5py.File(path, "r") as f:
            job, summary = f.attrs.get("job"), f.attrs.get("summary")
    except OSError:  # unreadable (e.g. truncated): `jaxdem plot`'s own check names it
        return None
    if job != JOB:
        return None
    if summary is None:
        raise ValueError(f"{path}: the fit has not ended (continue it: jaxdem calibrate flow-rule --resume {path})")
    return json.loads(summary)


def plot_result_file(path: str, out_dir=None):
    """`jaxdem plot` hook: figures of a saved fit result (a collision fit's JSON, or a
    flow-rule fit's run file) next to it (or in out_dir); None when `path` is neither."""
    result = read_result(path)
    summary = None if result is not None else _flow_rule_summary(path)
    if result is None and summary is None:
        return None
    if out_dir:
        os.makedirs(out_dir, exist_ok=True)
    folder = os.path.abspath(out_dir or os.path.dirname(os.path.abspath(path)))
    stem = os.path.join(folder, os.path.splitext(os.path.basename(path))[0])
    return plot_result(result, stem) if result is not None else plot_flow_rule(summary, stem)


def plot_flow_rule(summary: dict, stem: str) -> list:
    """A flow-rule fit's figures: stem_vx.png (mean_vx against theta per h: data with
    their sigma, predictions at the fitted point with their sem) and stem_iterations.png
    (each fitted coefficient and the loss per iteration). Returns their paths."""
    import numpy as np

    from jaxdem.app.plot import pyplot
    plt = pyplot()
    rows = summary["predicted"]
    fig, ax = plt.subplots(figsize=(5, 3.8))
    for k, h in enumerate(sorted({r["h"] for r in rows})):
        sel = sorted((r for r in rows if r["h"] == h), key=lambda r: r["theta_deg"])
        t = np.asarray([r["theta_deg"] for r in sel])
        color = f"C{k}"
        ax.errorbar(t, [r["measured"] for r in sel], yerr=[r["sigma"] or 0.0 for r in sel], fmt="o", color=color,
                    mfc="none", label=f"data, h = {h:g} d")
        ax.errorbar(t, [r["mean_vx"] for r in sel], yerr=[r["sem"] for r in sel], fmt="x-", color=color,
                    label=f"fit, h = {h:g} d")
    ax.set(xlabel="theta (deg)", ylabel="mean_vx (d/tau)",
           title=f"{', '.join(f'{n} = {summary[n]:.4g}' for n in summary['fit'])}: "
                 f"{'converged' if summary['converged'] else 'not converged'}")
    ax.legend(fontsize=7)
    fig.tight_layout()
    paths = [f"{stem}_vx.png", f"{stem}_iterations.png"]
    fig.savefig(paths[0], dpi=120)
    plt.close(fig)
    names = summary["fit"]
    fig, axes = plt.subplots(1, len(names) + 1, figsize=(4 * (len(names) + 1), 3.2))
    k = np.arange(1, summary["iterations"] + 1)
    for ax, n in zip(axes, names):
        ax.plot(k, summary[f"{n}_history"], "k.-")
        ax.set(xlabel="iteration", ylabel=n)
    a2 = axes[-1]
    a2.semilogy(k, np.maximum(summary["loss_history"], 1e-300), "k.-")
    a2.set(xlabel="iteration", ylabel="loss (mean weighted r^2)")
    fig.tight_layout()
    fig.savefig(paths[1], dpi=120)
    plt.close(fig)
    return paths
