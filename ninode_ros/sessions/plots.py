"""The experiment's two figures (matplotlib, Agg backend, PNG).

* `plot_trajectories`: positions under the LSTM and the NINODE (the paper's Fig. 3): left, each mass for the first
  4 s; right, |q(t)| on a log scale over the whole horizon.
* `plot_cost_vs_r`: the final J of each trained controller and the open-loop lower bound against r, log-log (the
  paper's Fig. 4), and J / J_lower_bound against r.
* `plot_robustness`: `ninode robustness`'s distributions over a family's members.
"""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use('Agg')
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

LABELS = {'ninode': 'NINODE', 'linear_ni': 'linear NI', 'ppf': 'PPF', 'lstm': 'LSTM',
          'lqr_full_state': 'LQR (full state)', 'open_loop_optimum': 'open-loop optimum (lower bound)',
          'zero': 'no control'}
STYLES = {'ninode': dict(color='C3', marker='o'), 'linear_ni': dict(color='C0', marker='s'),
          'ppf': dict(color='C2', marker='^'), 'lstm': dict(color='C1', marker='v'),
          'open_loop_optimum': dict(color='k', marker='x', linestyle='--'),
          'lqr_full_state': dict(color='0.5', marker='+', linestyle=':')}


def plot_trajectories(path, h: float, q0, trajectories: dict, r: float, first_seconds: float = 4.0,
                      unit: str = 'm') -> None:
    """trajectories: {label: q array (N, n) of positions after each step}; q0 is prepended (t = 0); unit: of the
    positions on the axes ('m' for the chain; an MJCF plant's joints may be hinges, in rad)."""
    names = list(trajectories)
    fig, axes = plt.subplots(len(names), 2, figsize=(11, 3.2 * len(names)), squeeze=False)
    for row, name in enumerate(names):
        q = np.vstack([np.asarray(q0)[None], np.asarray(trajectories[name])])
        t = h * np.arange(q.shape[0])
        shown = t <= first_seconds + 1e-12
        ax = axes[row, 0]
        for i in range(q.shape[1]):
            ax.plot(t[shown], q[shown, i], label=f'$q_{i + 1}$')
        ax.axhline(0.0, color='0.6', linewidth=0.8)
        ax.set_title(f'{LABELS.get(name, name)}: positions (r = {r:g})')
        ax.set_xlabel('t [s]')
        ax.set_ylabel(f'q [{unit}]')
        ax.legend(loc='upper right')
        ax = axes[row, 1]
        ax.semilogy(t, np.maximum(np.linalg.norm(q, axis=1), 1e-300), color=STYLES.get(name, {}).get('color'))
        ax.set_title(f'{LABELS.get(name, name)}: |q| (log scale)')
        ax.set_xlabel('t [s]')
        ax.set_ylabel(f'|q| [{unit}]')
        ax.grid(True, which='both', alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_cost_vs_r(path, rows: list[dict], controllers=('ninode', 'linear_ni', 'ppf', 'lstm', 'open_loop_optimum'),
                   extra=('lqr_full_state',), direction=(1.0, 2.0, 3.0)) -> None:
    """Final J against r (log-log) for each controller, and J / J(open-loop optimum) against r; direction: the q0 of
    r = 1 (the axis label says q0 = r direction, shortened past six entries)."""
    def series(name):
        chosen = sorted((row['r'], row['J']) for row in rows if row['controller'] == name)
        return np.array([c[0] for c in chosen]), np.array([c[1] for c in chosen])

    bound_r, bound_j = series('open_loop_optimum')
    fig, (ax_j, ax_ratio) = plt.subplots(1, 2, figsize=(12, 4.5))
    for name in tuple(controllers) + tuple(extra):
        r, j = series(name)
        if r.size == 0:
            continue
        style = STYLES.get(name, {})
        ax_j.loglog(r, j, label=LABELS.get(name, name), **style)
        if name != 'open_loop_optimum' and bound_r.size:
            ratio = np.array([jj / bound_j[np.flatnonzero(bound_r == rr)[0]] for rr, jj in zip(r, j)
                              if rr in bound_r])
            ax_ratio.loglog([rr for rr in r if rr in bound_r], ratio, label=LABELS.get(name, name), **style)
    shown = ', '.join(f'{float(x):g}' for x in list(direction)[:6]) + (', ...' if len(direction) > 6 else '')
    ax_j.set_xlabel(f'r (q0 = r ({shown}))')
    ax_j.set_ylabel('final J')
    ax_j.set_title('final cost after training')
    ax_j.grid(True, which='both', alpha=0.3)
    ax_j.legend(fontsize=8)
    ax_ratio.axhline(1.0, color='k', linestyle='--', linewidth=0.8)
    ax_ratio.set_xlabel('r')
    ax_ratio.set_ylabel('J / J(open-loop optimum)')
    ax_ratio.set_title('cost relative to the lower bound')
    ax_ratio.grid(True, which='both', alpha=0.3)
    ax_ratio.legend(fontsize=8)
    for ax in (ax_j, ax_ratio):
        ax.set_xticks(sorted({row['r'] for row in rows}))
        ax.get_xaxis().set_major_formatter(matplotlib.ticker.FuncFormatter(lambda x, _: f'{x:g}'))
        ax.minorticks_off()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_robustness(path, results: dict) -> None:
    """Histograms of J, |q(T)|/|q0| and the convergence rate over a family's members, one colour per controller
    (results: name -> training.robustness.family_metrics dict)."""
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    panels = (('J', 'J', True), ('q_ratio', '|q(T)| / |q0|', True), ('rate', 'convergence rate (1/s)', False))
    for ax, (key, label, log) in zip(axes, panels):
        for name, r in results.items():
            values = np.asarray(r[key], float)
            values = values[np.isfinite(values) & ((values > 0) if log else True)]
            if values.size == 0:
                continue
            bins = (np.geomspace(values.min(), values.max() * 1.0001 + 1e-300, 30) if log and values.min() > 0
                    else 30)
            ax.hist(values, bins=bins, histtype='step', label=Path(str(name)).stem)
        if log:
            ax.set_xscale('log')
        ax.set_xlabel(label)
        ax.set_ylabel('members')
    _save_panels(fig, axes, path)


def _save_panels(fig, axes, path) -> None:
    """A row of panels with the controllers' legend in the first, written to path."""
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_imperfections(path, results: dict) -> None:
    """J against the size of each imperfection (noise std, resolution, delay, saturation fraction), one line per
    controller, the imperfection-free J dashed (results: name -> training.robustness.imperfection_sweep rows)."""
    kinds = (('noise_std', 'sensor noise std (m)', True), ('resolution', 'encoder resolution (m)', True),
             ('delay_steps', 'delay (samples)', False), ('saturation', 'saturation / nominal peak force', True))
    fig, axes = plt.subplots(1, 4, figsize=(16, 3.8))
    for ax, (kind, label, log_x) in zip(axes, kinds):
        for i, (name, rows) in enumerate(results.items()):
            chosen = [r for r in rows if r['imperfection'] == kind and r['finite']]
            colour = f'C{i}'
            ax.plot([r['value'] for r in chosen], [r['J'] for r in chosen], 'o-', color=colour,
                    label=Path(str(name)).stem)
            ax.axhline(next(r['J'] for r in rows if r['imperfection'] == 'none'), color=colour, ls=':', lw=0.8)
        if log_x:
            ax.set_xscale('log')
        ax.set_yscale('log')
        ax.set_xlabel(label)
        ax.set_ylabel('J')
    _save_panels(fig, axes, path)
