"""A sweep's summary: results.md (per plant or family, per kind and r: J over the seeds and training values, the
certificates, the worst |q(T)|/|q0|; then every trial) and sweep.png (J against r, one panel per plant or family,
the median over the trials of each kind and every trial as a dot)."""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use('Agg')
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ninode_ros.sessions.plots import LABELS, STYLES  # noqa: E402


def source(row: dict) -> str:
    return row['plant'] if row.get('plant') is not None else f'family {row["family"]}'


def _groups(rows):
    groups: dict = {}
    for row in rows:
        groups.setdefault(source(row), {}).setdefault((row['controller'], row['r']), []).append(row)
    return groups


def summary_markdown(spec, rows: list, failed: dict) -> str:
    lines = [f'# Sweep {spec.path}', '',
             f'{len(rows)} of {len(spec.trials)} trials finished' + (f', {len(failed)} failed' if failed else '') + '.',
             '']
    for name, cells in _groups(rows).items():
        lines += [f'## {name}', '', '| kind | r | trials | J median | J best | J worst | certified | '
                  'worst q_final_ratio |', '|---|---|---|---|---|---|---|---|']
        for (kind, r), group in sorted(cells.items()):
            j = np.array([row['J'] for row in group])
            certified = [row['certified'] for row in group]
            cert = 'n/a' if all(c is None for c in certified) else f'{sum(bool(c) for c in certified)}/{len(group)}'
            lines.append(f'| {kind} | {r:g} | {len(group)} | {np.median(j):.6g} | {j.min():.6g} | {j.max():.6g} | '
                         f'{cert} | {max(row["q_final_ratio"] for row in group):.3g} |')
        lines.append('')
    lines += ['## Trials', '', '| trial | seed | J | certified | margin | train s | resumed at | params file |',
              '|---|---|---|---|---|---|---|---|']
    for row in rows:
        margin = '-' if row['certificate_margin'] is None else f'{row["certificate_margin"]:.4g}'
        lines.append(f'| {row["trial"]} | {row["seed"]} | {row["J"]:.6g} | {row["certified"]} | {margin} | '
                     f'{row["train_seconds"]:.1f} | {row["resumed_from_step"]} | {row["params_file"]} |')
    if failed:
        lines += ['', '## Failed (rerun the same command to retry them)', '']
        lines += [f'- {name}: {message}' for name, message in failed.items()]
    return '\n'.join(lines) + '\n'


def plot_sweep(path, rows: list) -> None:
    groups = _groups(rows)
    if not groups:
        return
    fig, axes = plt.subplots(1, len(groups), figsize=(5.0 * len(groups), 4.0), squeeze=False)
    for ax, (name, cells) in zip(axes[0], groups.items()):
        for kind in sorted({kind for kind, _ in cells}):
            style = dict(STYLES.get(kind, {}))
            r_values = sorted(r for k, r in cells if k == kind)
            medians = [np.median([row['J'] for row in cells[(kind, r)]]) for r in r_values]
            ax.plot(r_values, medians, label=LABELS.get(kind, kind), **style)
            for r in r_values:
                js = [row['J'] for row in cells[(kind, r)]]
                ax.scatter([r] * len(js), js, s=10, color=style.get('color'), alpha=0.5)
        ax.set_xscale('log')
        ax.set_yscale('log')
        ax.set_xlabel('r (q0 = r x the initial state)')
        ax.set_ylabel('J')
        ax.set_title(name, fontsize=9)
        ax.grid(True, which='both', alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_report(out_dir, spec, rows: list, failed: dict) -> None:
    out_dir = Path(out_dir)
    (out_dir / 'results.md').write_text(summary_markdown(spec, rows, failed))
    plot_sweep(out_dir / 'sweep.png', rows)
