"""PNG plots of a speed sweep, the Campbell diagram and recorded alarm levels.

Every ``plot_*`` function writes one PNG (Agg backend, no display needed), closes its figure
and returns the path written. Angles are plotted in degrees zero-to-peak, torques in Nm, power
in W, shear stress in MPa, frequency in Hz and speed in r/min, as in Mendes et al. (2008).

``plot_sweep_set`` writes the standard set of ``tva sweep``:
``order_amplitudes.png``, ``order_map.png``, ``end_torques.png``, ``damper.png`` (only with a
damper) and ``campbell.png``.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING, Iterable, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

import matplotlib

matplotlib.use('Agg')   # before pyplot: headless, also under ROS nodes and CI

import matplotlib.pyplot as plt  # noqa: E402
from matplotlib import colors as mcolors  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Patch  # noqa: E402

from tva_ros.core.config import VARIANT_TEXT  # noqa: E402
from tva_ros.core.errors import ParameterError  # noqa: E402
from tva_ros.core.excitation import RESONANT_ORDERS, main_orders  # noqa: E402
from tva_ros.core.limits import Level  # noqa: E402
from tva_ros.core.units import roman  # noqa: E402

if TYPE_CHECKING:   # pragma: no cover - typing only
    from tva_ros.core.pipeline import Results, Solver
    from tva_ros.core.config import EngineConfig
    from tva_ros.core.model import CriticalSpeed, Mode

DPI = 120
PathLike = str | os.PathLike

#: Orders plotted by default besides the main orders (the paper's figs 20-25).
DEFAULT_ORDERS = RESONANT_ORDERS

#: Orders of the order-amplitude plot besides the main orders: the resonant ones and 1.5, often
#: among the three largest at the pulley of an in-line six.
PLOT_ORDERS = (1.5,) + RESONANT_ORDERS

#: Standard file names written by ``plot_sweep_set``.
SWEEP_FILES = {
    'order_amplitudes': 'order_amplitudes.png',
    'order_map': 'order_map.png',
    'end_torques': 'end_torques.png',
    'damper': 'damper.png',
    'campbell': 'campbell.png',
}

#: Data-line colours: no orange or red, which mark the warning and permissible limits.
PALETTE = ('tab:blue', 'tab:green', 'tab:purple', 'tab:brown', 'tab:pink', 'tab:cyan',
           'tab:olive', 'tab:gray', 'navy', 'black')

LEVEL_COLOURS = ('#2ca02c', '#ffb000', '#d62728')     # OK green, WARN amber, ERROR red
LEVEL_NAMES = tuple(Level(i).name for i in range(len(LEVEL_COLOURS)))



# --------------------------------------------------------------------------- helpers

def config_title(cfg: 'EngineConfig') -> str:
    """'<engine name> - <damper variant>' for plot titles."""
    variant = VARIANT_TEXT.get(cfg.variant)
    if variant is None:
        variant = f'configuration {Path(str(cfg.variant)).name}'
    return f'{cfg.engine.name}\n{variant}'


def _main_orders(cfg: 'EngineConfig | None', max_order: float) -> tuple[float, ...]:
    """The main orders of the configuration's engine; of an in-line six four-stroke without one."""
    if cfg is None:
        return main_orders(6, 4, max_order)
    return main_orders(cfg.engine.cylinders, cfg.engine.strokes, max_order)


def _order_text(k: float) -> str:
    return f'{k:g}'


def _station_index(results: 'Results', station: str | int) -> tuple[int, str]:
    names = results.station_names
    if isinstance(station, (int, np.integer)):
        return int(station), names[int(station)]
    if station not in names:
        raise ParameterError(f'unknown station {station!r} (stations: {", ".join(names)})')
    return names.index(station), station


def _order_index(results: 'Results', order: float) -> int:
    idx = np.flatnonzero(np.isclose(results.orders, order))
    if idx.size == 0:
        raise ParameterError(f'order {order:g} is not computed (orders {results.orders[0]:g} .. '
                         f'{results.orders[-1]:g} in steps of 0.5)')
    return int(idx[0])


def _band(limit) -> tuple[float, ...]:
    """A Band, (warn, error) pair or single value -> sorted tuple of limit lines."""
    if limit is None:
        return ()
    if hasattr(limit, 'warn') and hasattr(limit, 'error'):
        return (float(limit.warn), float(limit.error))
    return tuple(sorted(float(x) for x in np.atleast_1d(np.asarray(limit, dtype=float))))


#: PNG compression (zlib level): 1 writes a figure several times faster than the default 6 for
#: files about a third larger (plots of flat colours and lines compress well at any level).
PNG_COMPRESS_LEVEL = 1


def _save(fig, path: PathLike) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        fig.savefig(path, dpi=DPI, pil_kwargs={'compress_level': PNG_COMPRESS_LEVEL})
    finally:
        plt.close(fig)
    return path


def warm_up() -> None:
    """Draw and discard one small figure with the kinds of artist the plots use (lines, limit
    lines, boxed and bold texts, legends with titles, a log colour map with its colour bar and a
    contour, a PNG written): matplotlib's first-figure costs (fonts, glyph and text caches,
    colour maps) paid ahead, by a process that will draw the plots later (``apps.plot_workers``)."""
    import io
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(4, 3))
    for i, c in enumerate(PALETTE[:3]):
        ax1.plot([0.0, 1.0], [i, i + 1.0], color=c, lw=1.4, label=f'order {i}')
    ax1.axhline(1.0, color='red', ls='--', lw=1.4)
    ax1.axvline(0.5, color='tab:blue', ls=':', lw=1.1)
    ax1.text(0.5, 0.9, ' 6/I ', transform=ax1.get_xaxis_transform(), fontsize=8, fontweight='bold',
             bbox=dict(facecolor='white', edgecolor='none', alpha=0.7, pad=0.5))
    ax1.legend(loc='upper left', bbox_to_anchor=(1.01, 1.0), fontsize=9, title='orders', title_fontsize=9)
    ax1.set_title('warm-up\nfigure', fontsize=10)
    ax1.set_ylabel('deg')
    grid = np.arange(4.0)
    z = np.outer(grid + 1.0, grid + 1.0)
    mesh = ax2.pcolormesh(grid, grid, z[:3, :3], shading='flat', cmap='viridis',
                          norm=mcolors.LogNorm(vmin=1.0, vmax=16.0))
    fig.colorbar(mesh, ax=ax2).set_label('deg (log scale)')
    ax2.contour(grid, grid, z, levels=[5.0], colors='red', linewidths=1.4)
    ax2.axvspan(0.5, 1.5, color=LEVEL_COLOURS[1], alpha=0.3, lw=0)
    ax2.set_xlabel('engine speed, r/min')
    fig.savefig(io.BytesIO(), format='png', dpi=DPI, pil_kwargs={'compress_level': PNG_COMPRESS_LEVEL})
    plt.close(fig)


def _check(results: 'Results', name: str):
    for c in results.checks:
        if c.name == name:
            return c
    return None


def _fixed_layout(fig, rows: int = 1, left: float = 0.9, right: float = 0.3, top: float = 0.5,
                  bottom: float = 0.6, gap: float = 0.45, legend=None, label_width: list | None = None) -> None:
    """Margins in inches instead of constrained layout (which measures every tick label of every
    axis once more before the drawing: most of a figure's time). ``legend``: an outside legend
    on the right, measured; ``label_width``: texts on the left (tick labels), measured."""
    w, h = fig.get_size_inches()
    if legend is not None or label_width:
        renderer = fig.canvas.get_renderer()
        if legend is not None:
            right = max(right, legend.get_window_extent(renderer).width / fig.dpi + 0.3)
        if label_width:
            left = max(left, max(t.get_window_extent(renderer).width for t in label_width) / fig.dpi + 0.35)
    axes_h = (h - top - bottom - (rows - 1) * gap) / rows
    fig.subplots_adjust(left=left / w, right=1 - right / w, top=1 - top / h, bottom=bottom / h,
                        hspace=gap / axes_h if rows > 1 else 0.0)


def _title_height(text: str, fontsize: float) -> float:
    """Inches that a title of these lines needs above an axes (or a figure)."""
    return 0.2 + (text.count('\n') + 1) * fontsize * 1.35 / 72


def _speed_axis(ax, speed) -> None:
    ax.set_xlim(float(np.min(speed)), float(np.max(speed)))
    ax.grid(True, which='major', alpha=0.4)     # no minor grid: hundreds of tick artists per axis


# --------------------------------------------------------------------------- order amplitudes

def plot_order_amplitudes(results: 'Results', station: str | int,
                          orders: Sequence[float] | None = None,
                          path: PathLike = 'order_amplitudes.png',
                          critical_speeds: Iterable['CriticalSpeed'] | None = None,
                          limit_deg=None, elastic_deg: ArrayLike | None = None) -> Path:
    """Order amplitudes (deg, zero-to-peak) at ``station`` against speed, one line per order.

    ``orders`` defaults to 1.5, 3, 4.5, 6, 7.5, 9 plus the main orders (12 for an in-line six).
    ``limit_deg``: a ``Band`` (warn/error), a (warn, error) pair or one value, drawn dashed.
    ``critical_speeds``: resonances of the plotted orders are marked by vertical dotted lines
    in the colour of their order, labelled like '6/I'.
    ``elastic_deg`` (S, 24): the order amplitudes of the station's elastic angle (relative to the
    rigid-body rotation, ``Solver.elastic_amplitude_deg``), which the limit applies to: then the
    orders drawn are those, the checked value (their maximum over all orders) is drawn in black
    against the limit, and the largest absolute amplitude, labelled as such, in grey.
    """
    cfg = results.config
    j, sname = _station_index(results, station)
    if orders is None:
        orders = sorted(set(PLOT_ORDERS) | set(_main_orders(cfg, float(results.orders[-1]))))
    orders = [float(k) for k in orders]
    major = set(_main_orders(cfg, float(results.orders[-1])))
    speed = results.speed_rpm
    absolute = results.amplitude_deg[:, :, j]
    amp = absolute if elastic_deg is None else np.asarray(elastic_deg, dtype=float)
    if amp.shape != absolute.shape:
        raise ParameterError(f'elastic_deg has shape {amp.shape}, expected {absolute.shape} (speeds, orders)')

    fig, ax = plt.subplots(figsize=(10, 6))
    colour = {}
    for i, k in enumerate(orders):
        c = PALETTE[i % len(PALETTE)]
        colour[k] = c
        ax.plot(speed, amp[:, _order_index(results, k)], color=c,
                lw=2.2 if k in major else 1.4, label=f'order {_order_text(k)}')

    ymax = float(np.max(amp[:, [_order_index(results, k) for k in orders]])) if orders else 1.0
    if elastic_deg is not None:
        checked = amp.max(axis=1)
        ax.plot(speed, checked, color='black', lw=1.6,
                label=f'checked: elastic angle, max over all orders (peak {checked.max():.3g} deg)')
        ax.plot(speed, absolute.max(axis=1), color='0.6', lw=1.0, ls='-.',
                label='absolute angle, max over all orders (not checked)')
        ymax = max(ymax, float(checked.max()), float(absolute.max()))
    band = _band(limit_deg)
    if len(band) == 2:
        lines = ((band[1], 'red', 'permissible'), (band[0], 'darkorange', 'warning'))
    else:
        lines = tuple((v, 'red', 'limit') for v in band)
    for value, col, txt in lines:
        ax.axhline(value, color=col, ls='--', lw=1.4, label=f'{txt} {value:g} deg')
    if band:
        ymax = max(ymax, max(band))
    ax.set_ylim(0, (1.25 if critical_speeds is not None else 1.1) * ymax)

    if critical_speeds is not None:
        lo, hi = float(np.min(speed)), float(np.max(speed))
        crit = [c for c in critical_speeds
                if lo <= c.speed_rpm <= hi and any(np.isclose(c.order, k) for k in orders)]
        for n, c in enumerate(sorted(crit, key=lambda c: c.speed_rpm)):
            col = next(colour[k] for k in orders if np.isclose(c.order, k))
            ax.axvline(c.speed_rpm, color=col, ls=':', lw=1.1)
            # alternate heights so neighbouring labels do not overlap
            y = 0.99 - 0.045 * (n % 3)
            right = c.speed_rpm > lo + 0.93 * (hi - lo)
            ax.text(c.speed_rpm, y, f' {c.label} ' , transform=ax.get_xaxis_transform(),
                    color=col, fontsize=8, ha='right' if right else 'left', va='top',
                    fontweight='bold',
                    bbox=dict(facecolor='white', edgecolor='none', alpha=0.7, pad=0.5))
        if crit:
            ax.plot([], [], color='grey', ls=':', lw=1.1, label='critical speed (order/mode)')

    _speed_axis(ax, speed)
    ax.set_xlabel('engine speed, r/min')
    what = 'elastic angle' if elastic_deg is not None else 'order amplitude'
    ax.set_ylabel(f'{what} at {sname}, deg (zero-to-peak per order)')
    title = (f'Torsional vibration order amplitudes at {sname}'
             + ('\nelastic angle (relative to the rigid-body rotation): the checked quantity'
                if elastic_deg is not None else '')
             + f'\n{config_title(cfg)}')
    ax.set_title(title, fontsize=10, y=1.0)
    leg = ax.legend(loc='upper left', bbox_to_anchor=(1.01, 1.0), fontsize=9, frameon=True,
                    title='orders / limits', title_fontsize=9)
    _fixed_layout(fig, top=_title_height(title, 10), legend=leg)
    return _save(fig, path)


def plot_order_map(results: 'Results', station: str | int,
                   path: PathLike = 'order_map.png',
                   modes: Sequence['Mode'] | None = None) -> Path:
    """Waterfall view as a colour map: speed on x, order on y, amplitude (deg, log colour scale).

    Main orders are marked by horizontal lines; with ``modes`` the resonance curves
    k = 60 f / n of the elastic modes are drawn as well.
    """
    cfg = results.config
    j, sname = _station_index(results, station)
    speed = np.asarray(results.speed_rpm, dtype=float)
    orders = np.asarray(results.orders, dtype=float)
    amp = results.amplitude_deg[:, :, j].T            # (orders, S)

    def edges(x):
        if x.size == 1:
            return np.array([x[0] - 0.5, x[0] + 0.5])
        mid = 0.5 * (x[1:] + x[:-1])
        return np.concatenate([[x[0] - (mid[0] - x[0])], mid, [x[-1] + (x[-1] - mid[-1])]])

    vmax = float(np.max(amp)) if np.max(amp) > 0 else 1.0
    vmin = max(vmax * 1e-3, 1e-6)
    fig, ax = plt.subplots(figsize=(10, 6))
    title = f'Order map at {sname}' + (' with resonance lines' if modes else '') + f'\n{config_title(cfg)}'
    _fixed_layout(fig, top=_title_height(title, 11), right=0.1)      # before the colorbar takes its part
    mesh = ax.pcolormesh(edges(speed), edges(orders), np.clip(amp, vmin, None), shading='flat',
                         cmap='viridis', norm=mcolors.LogNorm(vmin=vmin, vmax=vmax))
    cb = fig.colorbar(mesh, ax=ax, pad=0.02)
    cb.set_label(f'order amplitude at {sname}, deg (zero-to-peak, log scale)')
    limit = _band(cfg.limits.order_amplitude_deg)
    handles = []
    if limit and np.max(amp) >= limit[-1] and speed.size >= 2:
        # each order is a band k +- 0.25: outline the cells above the permissible amplitude
        # (a contour needs two speeds at least: a run at one steady speed shows the cells alone)
        y_fine = np.ravel([[k - 0.24, k + 0.24] for k in orders])
        z_fine = np.repeat(amp, 2, axis=0)
        ax.contour(speed, y_fine, z_fine, levels=[limit[-1]], colors='red', linewidths=1.4)
        cb.ax.axhline(limit[-1], color='red', lw=1.5)
        handles.append(Line2D([], [], color='red', lw=1.4,
                              label=f'above permissible {limit[-1]:g} deg'))

    for k in _main_orders(cfg, float(orders[-1])):
        ax.axhline(k, color='white', lw=0.8, alpha=0.8, ls='-')
        ax.text(speed[-1], k, f' {k:g} ', color='white', fontsize=8, ha='right', va='bottom')
    if modes:
        n = np.linspace(speed[0], speed[-1], 200)
        for m in modes[1:]:
            k = 60.0 * m.frequency_hz / n
            if np.any((k >= orders[0]) & (k <= orders[-1])):
                ax.plot(n, k, color='white', ls='--', lw=1.0)
                inside = np.flatnonzero((k >= orders[0]) & (k <= orders[-1]))
                i = inside[len(inside) // 2]
                ax.text(n[i], k[i], f' mode {roman(m.number)} ({m.frequency_hz:.0f} Hz)',
                        color='white', fontsize=8, ha='left', va='bottom')
    if modes:
        handles.append(Line2D([], [], color='white', ls='--', lw=1.0,
                              label='resonance k = 60 f / n'))
    if handles:
        leg = ax.legend(handles=handles, loc='upper right', bbox_to_anchor=(1.0, 0.965),
                        fontsize=8, facecolor='0.25', labelcolor='white', framealpha=0.85)
        leg.get_frame().set_edgecolor('none')
    ax.set_ylim(orders[0] - 0.25, orders[-1] + 0.25)
    ax.set_xlim(edges(speed)[0], edges(speed)[-1])
    ax.set_yticks(np.arange(1, orders[-1] + 0.1, 1.0))
    ax.set_yticks(orders, minor=True)
    ax.set_xlabel('engine speed, r/min')
    ax.set_ylabel('order (per crankshaft revolution)')
    ax.set_title(title, fontsize=11, y=1.0)
    return _save(fig, path)


# --------------------------------------------------------------------------- loads

def plot_end_torques(results: 'Results', path: PathLike = 'end_torques.png') -> Path:
    """Front- and rear-end peak torque (mean + vibratory, Nm) against speed with their limits."""
    cfg = results.config
    speed = results.speed_rpm
    parts = [('front_end', 'front_end_torque', 'Front end (pulley - gear train)'),
             ('rear_end', 'rear_end_torque', 'Rear end (crank 6 - flywheel)')]
    parts = [p for p in parts if p[0] in results.sections]
    fig, axes = plt.subplots(len(parts), 1, figsize=(10, 3.6 * len(parts) + 0.8), sharex=True, squeeze=False)
    for ax, (sec, chk_name, title) in zip(axes[:, 0], parts):
        value = results.sections[sec].peak_Nm
        ax.plot(speed, value, color='tab:blue', lw=2, label='peak torque')
        top = float(np.max(value))
        chk = _check(results, chk_name)
        if chk is not None:
            warn = np.broadcast_to(chk.warn, speed.shape)
            err = np.broadcast_to(chk.error, speed.shape)
            ax.plot(speed, err, color='red', ls='--', lw=1.5,
                    label=f'permissible {float(np.max(err)):.0f} Nm')
            ax.plot(speed, warn, color='darkorange', ls='--', lw=1.2,
                    label=f'warning {float(np.max(warn)):.0f} Nm')
            over = value >= err
            if np.any(over):
                ax.fill_between(speed, err, value, where=over, color='red', alpha=0.2,
                                label='exceeded')
            top = max(top, float(np.max(err)))
        ax.set_ylim(0, 1.12 * top)
        ax.set_ylabel('torque, Nm')
        ax.set_title(title, fontsize=10, loc='left', y=1.0)
        _speed_axis(ax, speed)
        ax.legend(loc='upper left', fontsize=9)
    axes[-1, 0].set_xlabel('engine speed, r/min')
    suptitle = f'End torques (mean + vibratory peak over the cycle)\n{config_title(cfg)}'
    fig.suptitle(suptitle, fontsize=11)
    _fixed_layout(fig, rows=len(parts), top=_title_height(suptitle, 11) + _title_height('', 10), gap=0.45)
    return _save(fig, path)


def plot_damper(results: 'Results', path: PathLike = 'damper.png') -> Path | None:
    """Damper dissipated power per element with its permissible value; for rubber also the
    shear stress (MPa) against its 0.3 / 0.4 MPa band. ``None`` without a damper."""
    cfg = results.config
    if not results.damper_power_W:
        return None
    speed = results.speed_rpm
    has_shear = bool(results.shear_stress_Pa)
    n_ax = 2 if has_shear else 1
    fig, axes = plt.subplots(n_ax, 1, figsize=(10, 3.8 * n_ax + 0.8), sharex=True, squeeze=False)
    ax = axes[0, 0]
    top = 0.0
    names = list(results.damper_power_W)
    perms = {n: np.broadcast_to(results.permissible_power_W[n], speed.shape)
             for n in names if n in results.permissible_power_W}
    shared = len(perms) > 1 and all(np.allclose(p, next(iter(perms.values()))) for p in perms.values())
    for i, name in enumerate(names):
        power = results.damper_power_W[name]
        c = PALETTE[i % len(PALETTE)]
        ax.plot(speed, power, color=c, lw=2, label=f'{name}: dissipated power')
        top = max(top, float(np.max(power)))
    for i, name in enumerate(names):
        c = PALETTE[i % len(PALETTE)]
        if name in perms and not (shared and i > 0):
            perm = perms[name]
            who = 'each element' if shared else name
            if len(perms) == 1:
                who = ''
            col_e, col_w = ('red', 'darkorange') if (shared or len(perms) == 1) else (c, c)
            const = np.allclose(perm, perm[0])
            value = f' {float(perm[0]):.0f} W' if const else ''
            ax.plot(speed, perm, color=col_e, ls='--', lw=1.5,
                    label=f'permissible{value}' + (f' ({who})' if who else ''))
            chk = _check(results, f'damper_power[{name}]')
            if chk is not None:
                warn = np.broadcast_to(chk.warn, speed.shape)
                ax.plot(speed, warn, color=col_w, ls=(0, (2, 2)), lw=1.1,
                        label=f'warning {float(warn[0]):.0f} W' if const else
                        f'warning ({float(np.mean(warn / perm)) * 100:.0f} % of permissible)')
            top = max(top, float(np.max(perm)))
    ax.set_ylim(0, 1.12 * top if top > 0 else 1.0)
    ax.set_ylabel('power, W')
    ax.set_title('Dissipated power (cycle average, all orders)', fontsize=10, loc='left', y=1.0)
    _speed_axis(ax, speed)
    ax.legend(loc='upper left', fontsize=9)

    if has_shear:
        ax = axes[1, 0]
        top = 0.0
        band = None
        for i, (name, tau) in enumerate(results.shear_stress_Pa.items()):
            ax.plot(speed, tau / 1e6, color=PALETTE[i % len(PALETTE)], lw=2, label=f'{name}: shear stress')
            top = max(top, float(np.max(tau)) / 1e6)
            chk = _check(results, f'rubber_shear_stress[{name}]')
            if chk is not None and band is None:
                band = (float(np.max(chk.warn)), float(np.max(chk.error)))
        if band is None and cfg.limits.rubber_shear_stress_MPa is not None:
            band = _band(cfg.limits.rubber_shear_stress_MPa)
        if band:
            ax.axhspan(band[0], band[1], color='orange', alpha=0.15)
            ax.axhline(band[0], color='darkorange', ls='--', lw=1.2, label=f'warning {band[0]:g} MPa')
            ax.axhline(band[1], color='red', ls='--', lw=1.5, label=f'permissible {band[1]:g} MPa')
            top = max(top, band[1])
        ax.set_ylim(0, 1.12 * top if top > 0 else 1.0)
        ax.set_ylabel('shear stress, MPa')
        ax.set_title('Rubber shear stress (maximum over the cycle)', fontsize=10, loc='left', y=1.0)
        _speed_axis(ax, speed)
        ax.legend(loc='upper left', fontsize=9)

    axes[-1, 0].set_xlabel('engine speed, r/min')
    suptitle = f'Damper loads\n{config_title(cfg)}'
    fig.suptitle(suptitle, fontsize=11)
    _fixed_layout(fig, rows=n_ax, top=_title_height(suptitle, 11) + _title_height('', 10), gap=0.45)
    return _save(fig, path)


# --------------------------------------------------------------------------- Campbell

def plot_campbell(modes: Sequence['Mode'], critical_speeds: Iterable['CriticalSpeed'],
                  orders: ArrayLike, speed_range_rpm: tuple[float, float],
                  path: PathLike = 'campbell.png', config: 'EngineConfig | None' = None,
                  label_orders: Iterable[float] | None = None) -> Path:
    """Campbell diagram: frequency (Hz) against speed (r/min).

    Order lines f = k n / 60 (main orders 3, 6, 9, 12 bold), horizontal lines at the natural
    frequencies inside the plotted range, critical speeds as dots labelled like '6/I'.
    ``label_orders`` restricts the text labels (default: all critical speeds when there are
    at most 20, else the main orders and 4.5, 7.5); every critical speed still gets a dot.
    ``config`` (optional) names the engine in the title and sets the main orders.
    """
    orders = np.asarray(orders, dtype=float)
    lo, hi = float(speed_range_rpm[0]), float(speed_range_rpm[1])
    majors = set(_main_orders(config, float(orders.max())))
    fmax = float(orders.max()) * hi / 60.0 * 1.05
    n = np.array([0.0, hi])

    fig, ax = plt.subplots(figsize=(10, 7), constrained_layout=True)
    ax.axvspan(lo, hi, color='tab:blue', alpha=0.06, lw=0)
    for k in orders:
        major = any(np.isclose(k, m) for m in majors)
        ax.plot(n, k * n / 60.0, color='black' if major else 'grey',
                lw=1.8 if major else 0.6, alpha=1.0 if major else 0.7, zorder=2)
        # label at the right edge, or at the top edge where the line leaves the plot
        f_end = k * hi / 60.0
        if f_end <= fmax:
            ax.text(hi, f_end, f' {k:g}', fontsize=8 if major else 6.5, va='center', ha='left',
                    fontweight='bold' if major else 'normal', clip_on=False)

    elastic = [m for m in modes if m.number > 0 and 0 < m.frequency_hz <= fmax]
    for m in elastic:
        ax.axhline(m.frequency_hz, color='tab:blue', ls='--', lw=1.1, zorder=1)
        ax.text(0.01 * hi, m.frequency_hz, f'mode {roman(m.number)}: {m.frequency_hz:.1f} Hz',
                color='tab:blue', fontsize=8, va='bottom', ha='left',
                bbox=dict(facecolor='white', edgecolor='none', alpha=0.8, pad=0.5))

    crit = [c for c in critical_speeds if lo <= c.speed_rpm <= hi]
    if label_orders is None:
        label_set = None if len(crit) <= 20 else majors | {4.5, 7.5}
    else:
        label_set = {float(k) for k in label_orders}
    for c in crit:
        major = any(np.isclose(c.order, m) for m in majors)
        ax.plot(c.speed_rpm, c.frequency_hz, 'o', ms=6 if major else 4,
                color='red' if major else 'tab:red', mec='black' if major else 'none', zorder=4)
        if label_set is None or any(np.isclose(c.order, k) for k in label_set):
            right = c.speed_rpm > 0.93 * hi
            ax.annotate(c.label, (c.speed_rpm, c.frequency_hz), xytext=(-4 if right else 4, 3),
                        textcoords='offset points', ha='right' if right else 'left', fontsize=8, color='darkred',
                        fontweight='bold' if major else 'normal', zorder=5,
                        bbox=dict(facecolor='white', edgecolor='none', alpha=0.7, pad=0.3))

    ax.set_xlim(0, hi)
    ax.set_ylim(0, fmax)
    ax.set_xlabel('engine speed, r/min')
    ax.set_ylabel('frequency, Hz')
    ax.grid(True, alpha=0.3)
    title = 'Campbell diagram'
    if config is not None:
        title += f'\n{config_title(config)}'
    ax.set_title(title, fontsize=11, y=1.0)
    handles = [Line2D([], [], color='black', lw=1.8, label='main order (f = k n / 60)'),
               Line2D([], [], color='grey', lw=0.6, label='other orders, k = 0.5 ... 12'),
               Line2D([], [], color='tab:blue', ls='--', lw=1.1, label='natural frequency'),
               Line2D([], [], color='red', marker='o', ls='none', mec='black',
                      label='critical speed (order/mode)'),
               Patch(color='tab:blue', alpha=0.15, label=f'operating range {lo:g}-{hi:g} r/min')]
    if label_set is not None:
        handles.append(Line2D([], [], ls='none',
                              label='labels: orders ' + ', '.join(f'{k:g}' for k in sorted(label_set))))
    fig.legend(handles=handles, loc='outside lower center', ncol=3, fontsize=8, frameon=False)
    return _save(fig, path)


# --------------------------------------------------------------------------- recorded runs

def plot_alarm_timeline(time_s: ArrayLike, speed_rpm: ArrayLike, levels: ArrayLike,
                        path: PathLike = 'alarm_timeline.png',
                        names: Sequence[str] | None = None, title: str | None = None,
                        alarm_levels: ArrayLike | None = None) -> Path:
    """Speed against time on top, below one OK/WARN/ERROR strip per check.

    ``levels``: (checks, time) ints 0 = OK, 1 = WARN, 2 = ERROR (a 1-D array is one check).
    ``alarm_levels`` (time,): the monitor's alarm level, predictive approach warnings included
    (``AlarmTimeline.alarm_levels``), drawn as the top strip. Any length: the strips are drawn
    as one cell per run of unchanged levels and the speed line keeps every extreme.
    """
    from tva_ros.apps.envelope import decimate_minmax
    t = np.asarray(time_s, dtype=float)
    speed = np.asarray(speed_rpm, dtype=float)
    lev = np.asarray(levels)
    if lev.ndim == 1:
        lev = lev[None, :]
    if lev.shape[-1] != t.size or speed.size != t.size:
        raise ParameterError(f'time ({t.size}), speed ({speed.size}) and levels {lev.shape} '
                         'must have the same number of samples')
    n_chk = lev.shape[0]
    if names is None:
        names = [f'check {i + 1}' for i in range(n_chk)]
    if len(names) != n_chk:
        raise ParameterError(f'{len(names)} names for {n_chk} checks')
    names = list(names)
    if alarm_levels is not None:
        alarm = np.asarray(alarm_levels)
        if alarm.shape != (t.size,):
            raise ParameterError(f'alarm_levels has shape {alarm.shape}, expected ({t.size},)')
        lev = np.vstack([alarm[None, :], lev])
        names = ['ALARM (incl. approach WARN)'] + names
        n_chk += 1
    lev = np.clip(lev.astype(int), 0, 2)

    if t.size > 1:
        mid = 0.5 * (t[1:] + t[:-1])
        t_edges = np.concatenate([[t[0] - (mid[0] - t[0])], mid, [t[-1] + (t[-1] - mid[-1])]])
    else:
        t_edges = np.array([t[0] - 0.5, t[0] + 0.5]) if t.size else np.array([0.0, 1.0])
    if t.size:
        # one cell per run of samples with unchanged levels: the same picture, few cells
        change = np.flatnonzero(np.any(lev[:, 1:] != lev[:, :-1], axis=0)) + 1
        first = np.concatenate([[0], change])
        edges, cells = np.concatenate([t_edges[first], [t_edges[-1]]]), lev[:, first]
    else:
        edges, cells = t_edges, np.zeros((n_chk, 0), dtype=int)
    return _draw_alarm_runs(decimate_minmax(t, speed), edges, cells, names, alarm_levels is not None, path, title)


def plot_alarm_runs(speed_line: tuple[ArrayLike, ArrayLike], edges: ArrayLike, levels: ArrayLike,
                    path: PathLike = 'alarm_timeline.png', names: Sequence[str] | None = None,
                    title: str | None = None, alarm_levels: ArrayLike | None = None) -> Path:
    """``plot_alarm_timeline`` of a run already reduced to runs of unchanged levels (a streamed
    analysis keeps no per-cycle arrays: ``apps.run_summary.TimelineRuns``): ``speed_line`` (times,
    speeds) as drawn, ``edges`` (runs + 1,) s, ``levels`` (checks, runs), ``alarm_levels`` (runs,)."""
    lev = np.atleast_2d(np.asarray(levels))
    edges = np.asarray(edges, dtype=float)
    if edges.shape != (lev.shape[1] + 1,):
        raise ParameterError(f'{edges.size} edges for {lev.shape[1]} runs (expected one more)')
    names = [f'check {i + 1}' for i in range(lev.shape[0])] if names is None else list(names)
    if len(names) != lev.shape[0]:
        raise ParameterError(f'{len(names)} names for {lev.shape[0]} checks')
    if alarm_levels is not None:
        alarm = np.asarray(alarm_levels)
        if alarm.shape != (lev.shape[1],):
            raise ParameterError(f'alarm_levels has shape {alarm.shape}, expected ({lev.shape[1]},)')
        lev = np.vstack([alarm[None, :], lev])
        names = ['ALARM (incl. approach WARN)'] + names
    lev = np.clip(lev.astype(int), 0, 2)
    t, v = (np.asarray(x, dtype=float) for x in speed_line)
    return _draw_alarm_runs((t, v), edges, lev, names, alarm_levels is not None, path, title)


def _draw_alarm_runs(speed_line, edges: NDArray, cells: NDArray, names: list[str], with_alarm: bool,
                     path: PathLike, title: str | None) -> Path:
    n_chk = cells.shape[0]
    strip_h = max(1.2, 0.32 * n_chk)
    fig, (ax1, ax2) = plt.subplots(2, 1, sharex=True, figsize=(10, 3.6 + strip_h),
                                   gridspec_kw={'height_ratios': [3.0, strip_h]})
    ax1.plot(*speed_line, color='tab:blue', lw=1.5)
    ax1.set_ylabel('engine speed, r/min')
    ax1.grid(True, alpha=0.4)
    ax1.set_title(title or 'Recorded run: speed and alarm levels', fontsize=11, y=1.0)
    cmap = mcolors.ListedColormap(LEVEL_COLOURS)
    norm = mcolors.BoundaryNorm([-0.5, 0.5, 1.5, 2.5], 3)
    if cells.shape[1]:
        ax2.pcolormesh(edges, np.arange(n_chk + 1) - 0.5, cells, cmap=cmap, norm=norm, shading='flat')
    ax2.set_yticks(np.arange(n_chk))
    ax2.set_yticklabels(names, fontsize=8)
    ax2.set_ylim(n_chk - 0.5, -0.5)                   # first check on top
    for y in np.arange(n_chk - 1) + 0.5:
        ax2.axhline(y, color='white', lw=2.0 if (with_alarm and y == 0.5) else 1.0)
    ax2.set_xlabel('time, s')
    ax2.set_xlim(edges[0], edges[-1])
    ax2.grid(True, axis='x', alpha=0.3, color='black')
    leg = ax2.legend(handles=[Patch(color=c, label=n) for c, n in zip(LEVEL_COLOURS, LEVEL_NAMES)],
                     loc='upper left', bbox_to_anchor=(1.0, 1.0), fontsize=8, title='level',
                     title_fontsize=8)
    _fixed_layout(fig, rows=2, top=_title_height('', 11), gap=0.2, legend=leg, label_width=ax2.get_yticklabels())
    return _save(fig, path)


# --------------------------------------------------------------------------- standard set

def plot_sweep_set(results: 'Results', solver: 'Solver', out_dir: PathLike) -> list[Path]:
    """The plots of ``tva sweep`` in ``out_dir`` (created), file names as in ``SWEEP_FILES``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cfg = results.config
    station = cfg.measurement_station
    speed = results.speed_rpm
    written = [
        plot_order_amplitudes(results, station, path=out / SWEEP_FILES['order_amplitudes'],
                              critical_speeds=solver.critical_speeds,
                              limit_deg=cfg.limits.order_amplitude_deg,
                              elastic_deg=solver.elastic_amplitude_deg(results)
                              if hasattr(solver, 'elastic_amplitude_deg') else None),
        plot_order_map(results, station, out / SWEEP_FILES['order_map'], modes=solver.modes),
        plot_end_torques(results, out / SWEEP_FILES['end_torques']),
    ]
    damper = plot_damper(results, out / SWEEP_FILES['damper'])
    if damper is not None:
        written.append(damper)
    lo = min(float(np.min(speed)), cfg.engine.speed_min_rpm)
    hi = max(float(np.max(speed)), cfg.engine.speed_max_rpm)
    crit = solver.model.critical_speeds(results.orders, solver.modes, (lo, hi)) \
        if hasattr(solver, 'model') else solver.critical_speeds
    written.append(plot_campbell(solver.modes, crit, results.orders, (lo, hi),
                                 out / SWEEP_FILES['campbell'], config=cfg))
    return written


def plot_envelope(envelope, config: 'EngineConfig | None' = None,
                  path: PathLike = 'envelope.png') -> Path:
    """The safe operating envelope (``tva_ros.condition.envelope.Envelope``): the highest load at
    which every check passes against speed, the region above it shaded, coloured by the check
    that limits it."""
    speed = np.asarray(envelope.speed_rpm, dtype=float)
    safe = 100.0 * np.asarray(envelope.safe_load, dtype=float)
    top = 100.0 * envelope.max_load
    fig, ax = plt.subplots(figsize=(10, 4.6), constrained_layout=True)
    ax.fill_between(speed, 0.0, safe, color='#2ca02c', alpha=0.25, step='mid', label='every check passes')
    ax.plot(speed, safe, color='tab:blue', lw=2, drawstyle='steps-mid', label='highest safe load')
    limiting = np.array(envelope.limiting_check)
    for k, name in enumerate(sorted({n for n in limiting if n})):
        sel = limiting == name
        ax.fill_between(speed, safe, top, where=sel, step='mid', alpha=0.35,
                        color=PALETTE[(k + 2) % len(PALETTE)], label=f'fails: {name}')
    ax.set_ylim(0, 1.05 * top)
    ax.set_ylabel('load, % ' + ('of full-load torque' if envelope.basis == 'load' else 'of the current load'))
    ax.set_xlabel('engine speed, r/min')
    _speed_axis(ax, speed)
    ax.legend(loc='lower left', fontsize=9)
    title = 'Safe operating envelope: highest load at which every check passes'
    ax.set_title(title + (f'\n{config_title(config)}' if config is not None else ''), fontsize=11)
    return _save(fig, path)


def plot_measured_orders(speed_rpm: ArrayLike, measured, path: PathLike = 'measured_orders.png',
                         orders: Sequence[float] | None = None, station: str | None = None,
                         critical_speeds: Iterable['CriticalSpeed'] | None = None) -> Path:
    """Measured against model order amplitudes over speed at an encoder's station, side by side
    (the paper's Figs 20, measured, and 21, calculated): the same orders, colours and scale.

    ``measured``: a ``measurement.channel.Measured`` of the cycles at ``speed_rpm``; ``station``
    defaults to its first encoder's.
    """
    speed = np.asarray(speed_rpm, dtype=float)
    stations = measured.stations
    station = station or stations[0]
    if station not in stations:
        raise ParameterError(f'no encoder at station {station!r} (encoders at {", ".join(stations)})')
    s = stations.index(station)
    orders = [float(k) for k in (DEFAULT_ORDERS if orders is None else orders)]
    idx = [int(round(2 * k)) - 1 for k in orders]
    have = measured.present[:, s]
    by_speed = np.argsort(speed, kind='stable')
    fig, (ax_m, ax_c) = plt.subplots(1, 2, figsize=(14, 5.5), sharey=True, constrained_layout=True)
    ymax = 0.0
    for i, (k, j) in enumerate(zip(orders, idx)):
        c = PALETTE[i % len(PALETTE)]
        ax_m.plot(speed[have], measured.amplitude_deg[have, s, j], '.', ms=2.5, color=c, label=f'order {_order_text(k)}')
        ax_c.plot(speed[by_speed], measured.model_amplitude_deg[by_speed, s, j], color=c, lw=1.6,
                  label=f'order {_order_text(k)}')
        ymax = max(ymax, float(np.nanmax(measured.model_amplitude_deg[:, s, j])),
                   float(np.nanmax(measured.amplitude_deg[have, s, j], initial=0.0)))
    for ax, title in ((ax_m, f'measured (encoder) at the {station}'), (ax_c, f'model at the {station}')):
        for cs in critical_speeds or ():
            if cs.order in orders and speed.min() <= cs.speed_rpm <= speed.max():
                ax.axvline(cs.speed_rpm, color=PALETTE[orders.index(cs.order) % len(PALETTE)], ls=':', lw=1.0)
        ax.set_title(title)
        ax.set_xlabel('engine speed (r/min)')
        ax.grid(True, alpha=0.3)
    ax_m.set_ylabel('order amplitude (deg, zero-to-peak)')
    ax_m.set_ylim(0, 1.1 * ymax if ymax > 0 else 1.0)
    ax_c.legend(loc='upper left', fontsize=8)
    return _save(fig, path)
