"""The live view's page: bokeh figures (BokehJS inline, from the installed package) and plain
HTML panels, updated by one small script that polls the server's JSON (:mod:`.data`).

Panels (``?panel=NAME`` shows one alone, for a screenshot or a second screen): ``status``
(state, phase, progress and ETA), ``bsdf`` (one figure per incidence, θs on x, log BSDF on y,
one series per φs in its own colour and marker, 1σ bars, legend outside the data),
``orientation`` (calibration's orientation errors per field and iteration; the acquired points'
predicted errors), ``notices`` (warnings, errors and faults as log.jsonl records them),
``metadata`` and ``values`` (every point's BSDF as printed: 4 significant digits, σ 2).
"""

from __future__ import annotations

import html
import json
from typing import Any

from bsdf_instrument.view.data import Incidence

PANELS = ("status", "bsdf", "orientation", "notices", "metadata", "values")
#: rows the values table keeps (the latest points): a 100 000-point run's table would be ~10⁶
#: DOM nodes; every value is in ``bsdf-bench export``
MAX_VALUE_ROWS = 1000
#: significant digits of the BSDF in the values table (σ: 2)
BSDF_DIGITS = 4
#: distinct colours (Okabe–Ito, colour-blind safe, then extra) and markers: series k takes
#: colour k mod 10 and marker k // 10, so no two of 80 series look alike
COLOURS = ("#0072B2", "#E69F00", "#009E73", "#D55E00", "#CC79A7", "#56B4E9", "#000000",
           "#F0E442", "#8C564B", "#7F7F7F")
MARKERS = ("circle", "square", "triangle", "diamond", "inverted_triangle", "hex", "star",
           "plus")
OTHER = "other"


def series_style(index: int) -> dict[str, str]:
    return {"color": COLOURS[index % len(COLOURS)],
            "marker": MARKERS[(index // len(COLOURS)) % len(MARKERS)]}


def styles(incidences: list[Incidence]) -> dict[str, dict[str, dict[str, str]]]:
    """Per incidence key, per φs (``"%g"`` degrees): the series' colour and marker."""
    return {inc.key: {f"{ps:g}": series_style(k) for k, ps in enumerate(inc.phi_s_deg)}
            for inc in incidences}


def _bsdf_figure(title: str, name: str) -> Any:
    from bokeh.models import ColumnDataSource, Legend
    from bokeh.plotting import figure

    src = ColumnDataSource(name=name, data={c: [] for c in (
        "x", "y", "lo", "hi", "color", "marker", "series")})
    p = figure(title=title, y_axis_type="log", x_axis_label="θs (deg)",
               y_axis_label="BSDF (sr⁻¹)", width=560, height=330, x_range=(0, 90),
               tools="pan,wheel_zoom,box_zoom,reset,save,hover",
               tooltips=[("θs", "@x{0.0}°"), ("BSDF", "@y{0.000e}"), ("series", "@series")],
               name=f"figure:{name}")
    p.segment("x", "lo", "x", "hi", source=src, color="color", line_width=1.5)
    p.scatter("x", "y", source=src, color="color", marker="marker", size=8,
              fill_alpha=0.6, legend_field="series")
    legend = p.legend[0]
    p.center.remove(legend)  # outside the data: to the right of the axes
    p.add_layout(Legend(items=legend.items, title="φs", click_policy="hide"), "right")
    return p


def _orientation_figures() -> list[Any]:
    from bokeh.models import ColumnDataSource
    from bokeh.plotting import figure

    calib = ColumnDataSource(name="calibration", data={c: [] for c in (
        "x", "y", "color", "marker", "series")})
    p = figure(title="calibration: orientation error per field (geodesic angle)",
               x_axis_label="calibration field", y_axis_label="orientation error (arcsec)",
               width=560, height=330, tools="pan,wheel_zoom,box_zoom,reset,save,hover",
               tooltips=[("field", "@x"), ("error", "@y{0.0}″"), ("", "@series")],
               name="figure:calibration")
    p.scatter("x", "y", source=calib, color="color", marker="marker", size=8,
              legend_field="series")
    p.legend.location = "top_right"
    points = ColumnDataSource(name="point-errors", data={"x": [], "y": []})
    q = figure(title="acquisition: predicted orientation error of each point",
               x_axis_label="point (order measured)", y_axis_label="orientation error (arcsec)",
               width=560, height=330, tools="pan,wheel_zoom,box_zoom,reset,save",
               name="figure:point-errors")
    q.scatter("x", "y", source=points, size=5, color=COLOURS[0])
    return [p, q]


def build_page(incidences: list[Incidence], *, interval_s: float, run_label: str,
               max_rows: int = MAX_VALUE_ROWS) -> str:
    """The whole page (HTML with BokehJS inline): no request leaves the server it came from."""
    from bokeh.embed import components
    from bokeh.layouts import column, gridplot
    from bokeh.resources import INLINE

    figs = [_bsdf_figure(inc.title, f"bsdf:{inc.key}") for inc in incidences]
    other = _bsdf_figure("points of other incidences (not in the sequence's grid)",
                         f"bsdf:{OTHER}")
    other.visible = False  # shown by the page when such a point comes
    figs.append(other)
    bsdf = gridplot(figs, ncols=2, toolbar_location="right")
    orient = column(*_orientation_figures())
    script, (bsdf_div, orient_div) = components((bsdf, orient))
    config = {"interval_ms": max(int(interval_s * 1000), 100), "styles": styles(incidences),
              "incidences": [i.key for i in incidences], "other": OTHER,
              "bsdf_digits": BSDF_DIGITS, "colours": COLOURS, "markers": MARKERS,
              "max_rows": max(int(max_rows), 1)}
    body = _TEMPLATE.format(
        title=html.escape(run_label), resources=INLINE.render(), script=script,
        bsdf=bsdf_div, orientation=orient_div, config=json.dumps(config).replace("</", "<\\/"),
        n_panels=len(figs), poll=_POLL_JS)
    return body


_TEMPLATE = """<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8">
<title>bsdf-bench view: {title}</title>
<style>
body {{ font-family: sans-serif; margin: 1em; }}
section {{ margin-bottom: 1.5em; }}
h2 {{ font-size: 1.1em; border-bottom: 1px solid #ccc; }}
table {{ border-collapse: collapse; font-size: 0.9em; }}
td, th {{ padding: 0.1em 0.6em; border-bottom: 1px solid #eee; text-align: left; }}
#notices li.error, #notices li.critical {{ color: #b00; }}
#notices li.warning {{ color: #a60; }}
.bar {{ width: 20em; }}
body.single section {{ display: none; }}
body.single section.shown {{ display: block; }}
</style>
{resources}
</head>
<body data-ready="0" data-points="0" data-plotted="0" data-polls="0" data-notices="0"
      data-state="" data-panels="{n_panels}">
<h1>bsdf-bench view: {title}</h1>
<section id="status"><h2>Run</h2>
<p>state <b id="state">–</b>, phase <b id="phase">–</b>, status <b id="run-status">–</b>,
points <b id="npoints">0</b>; <span id="ended"></span></p>
<table id="progress"></table>
<p id="error"></p>
</section>
<section id="bsdf"><h2>BSDF so far (1σ bars; click a legend entry to hide it)</h2>
{bsdf}</section>
<section id="orientation"><h2>Orientation errors</h2>
<p id="calibration-stat">calibration: not stored yet</p>
{orientation}</section>
<section id="notices"><h2>Warnings, errors and faults</h2><ul id="notice-list"></ul></section>
<section id="metadata"><h2>Run metadata</h2><table id="metadata-table"></table></section>
<section id="values"><h2>Values (BSDF to 4 significant digits, σ to 2)</h2>
<table id="values-table"><thead><tr><th>phase</th><th>field</th><th>θi</th><th>φi</th>
<th>θs</th><th>φs</th><th>BSDF (sr⁻¹)</th><th>σ</th></tr></thead><tbody></tbody></table>
<p id="values-note"></p>
</section>
<script id="view-config" type="application/json">{config}</script>
{script}
<script>{poll}</script>
</body></html>
"""

_POLL_JS = r"""
(function () {
  const config = JSON.parse(document.getElementById('view-config').textContent);
  const query = new URLSearchParams(window.location.search);
  const token = query.get('token');
  const panel = query.get('panel');
  if (panel) {
    document.body.classList.add('single');
    const shown = document.getElementById(panel);
    if (shown) shown.classList.add('shown');
  }
  const body = document.body;
  let pointsHave = 0, noticesHave = 0, polls = 0, plotted = 0, calibShown = false;
  const history = [];
  const fmtG = (v, d) => (v === null || v === undefined) ? '' : Number(v).toPrecision(d);
  const el = (id) => document.getElementById(id);
  function cell(row, text) { const td = document.createElement('td');
    td.textContent = text; row.appendChild(td); return td; }
  function model(name) {
    const doc = window.Bokeh && Bokeh.documents && Bokeh.documents[0];
    return doc ? doc.get_model_by_name(name) : null;
  }
  function duration(s) {
    if (s === null || s === undefined) return '--:--';
    s = Math.max(0, Math.round(s));
    const h = Math.floor(s / 3600), m = Math.floor((s % 3600) / 60), x = s % 60;
    const mm = String(m).padStart(h ? 2 : 1, '0'), xx = String(x).padStart(2, '0');
    return h ? `${h}:${mm}:${xx}` : `${mm}:${xx}`;
  }
  function addPoints(points) {
    const grouped = {};
    const errors = {x: [], y: []};
    const tbody = el('values-table').tBodies[0];
    points.forEach(function (p, k) {
      const known = config.styles[p.incidence];
      const key = known ? p.incidence : config.other;
      const style = (known && known[String(p.phi_s)]) || {color: '#7F7F7F', marker: 'x'};
      const g = grouped[key] || (grouped[key] = {x: [], y: [], lo: [], hi: [], color: [],
                                                 marker: [], series: []});
      if (p.bsdf !== null && p.bsdf > 0) {
        const s = p.bsdf_std || 0;
        g.x.push(p.theta_s); g.y.push(p.bsdf);
        g.lo.push(Math.max(p.bsdf - s, p.bsdf / 100)); g.hi.push(p.bsdf + s);
        g.color.push(style.color); g.marker.push(style.marker);
        g.series.push(known ? `φs = ${p.phi_s}°`
                            : `θi = ${p.theta_i}°, φi = ${p.phi_i}°, φs = ${p.phi_s}°`);
      }
      if (p.orientation_error_arcsec !== null) {
        errors.x.push(pointsHave + k); errors.y.push(p.orientation_error_arcsec);
      }
      const row = tbody.insertRow();
      row.dataset.phase = p.phase; row.dataset.field = p.field;
      [p.phase, p.field, p.theta_i, p.phi_i, p.theta_s, p.phi_s].forEach((v) => cell(row, v));
      cell(row, fmtG(p.bsdf, config.bsdf_digits)).className = 'bsdf';
      cell(row, fmtG(p.bsdf_std, 2)).className = 'bsdf-std';
    });
    const cap = config.max_rows, total = pointsHave + points.length;
    while (tbody.rows.length > cap) tbody.deleteRow(0);
    el('values-note').textContent = total > cap
      ? `the latest ${cap} of ${total} points; bsdf-bench export writes them all` : '';
    Object.keys(grouped).forEach(function (key) {
      const src = model('bsdf:' + key);
      if (src) { src.stream(grouped[key]); plotted += grouped[key].x.length; }
      const fig = model('figure:bsdf:' + key);
      if (fig && !fig.visible) fig.visible = true;
    });
    const perr = model('point-errors');
    if (perr && errors.x.length) perr.stream(errors);
  }
  function showCalibration(cal) {
    const src = model('calibration');
    if (!cal || !src || calibShown) return;
    const data = {x: [], y: [], color: [], marker: [], series: []};
    const stats = [];
    cal.iterations.forEach(function (it, k) {
      const label = it.iteration === 0 ? 'theoretical alignment' : `iteration ${it.iteration}`;
      stats.push(`${label}: ${it.component_rms_arcsec.toFixed(1)}″`);
      it.geodesic_arcsec.forEach(function (v, i) {
        data.x.push(i); data.y.push(v);
        data.color.push(config.colours[k % config.colours.length]);
        data.marker.push(config.markers[Math.floor(k / config.colours.length)
                                        % config.markers.length]);
        data.series.push(label);
      });
    });
    src.data = data;
    el('calibration-stat').textContent = `calibration, ${cal.statistic}: ` + stats.join('; ');
    calibShown = true;
  }
  function showNotices(list) {
    const ul = el('notice-list');
    list.forEach(function (n) {
      const li = document.createElement('li');
      li.className = n.level || '';
      const extra = Object.keys(n).filter((k) => !['timestamp', 'level', 'event'].includes(k)
        && n[k] !== null).map((k) => `${k}=${typeof n[k] === 'object' ? JSON.stringify(n[k])
                                                                       : n[k]}`).join(' ');
      li.textContent = `${n.timestamp || ''} ${n.level || ''} ${n.event}: ${extra}`;
      li.dataset.event = n.event;
      ul.appendChild(li);
    });
  }
  function showStatus(s) {
    el('state').textContent = s.state || '–';
    el('phase').textContent = s.phase || '–';
    el('run-status').textContent = s.status;
    el('npoints').textContent = s.points_total;
    el('ended').textContent = s.ended ? `run ended: ${s.ended.state}` +
      (s.ended.reason ? ` (${s.ended.reason})` : '') + (s.ended.error ? `: ${s.ended.error}` : '')
      : '';
    const table = el('progress');
    table.replaceChildren();
    Object.keys(s.progress).forEach(function (phase) {
      const p = s.progress[phase];
      const row = table.insertRow();
      cell(row, phase);
      const bar = document.createElement('progress');
      bar.className = 'bar'; bar.max = p.total || 1; bar.value = p.done;
      row.insertCell().appendChild(bar);
      cell(row, `${p.done}/${p.total}`);
      cell(row, `ETA ${duration(p.eta_s)} (${p.eta_time})`);
    });
    const meta = el('metadata-table');
    meta.replaceChildren();
    Object.keys(s.metadata).forEach(function (k) {
      const row = meta.insertRow(); cell(row, k); cell(row, s.metadata[k] === null ? '–'
        : String(s.metadata[k]));
    });
  }
  async function poll() {
    try {
      if (!model('calibration')) { setTimeout(poll, 50); return; }  // BokehJS still embedding
      body.dataset.ready = '1';
      const q = new URLSearchParams({points_from: pointsHave, notices_from: noticesHave});
      if (token) q.set('token', token);
      const reply = await fetch('api/run?' + q.toString(), {cache: 'no-store'});
      if (!reply.ok) throw new Error(`the server answered ${reply.status}`);
      const s = await reply.json();
      if (s.points_from === pointsHave) { addPoints(s.points); pointsHave += s.points.length; }
      showNotices(s.notices); noticesHave = s.notices_total;
      showCalibration(s.calibration);
      showStatus(s);
      el('error').textContent = '';
      polls += 1;
      history.push(`${s.status}:${pointsHave}`);  // what each poll saw (tests, debugging)
      if (history.length > 200) history.shift();
      body.dataset.history = history.join(' ');
      Object.assign(body.dataset, {points: pointsHave, plotted: plotted, polls: polls,
                                   notices: noticesHave, state: s.state || '',
                                   status: s.status});
    } catch (e) {
      el('error').textContent = `cannot reach the view's server: ${e}`;
    }
    setTimeout(poll, config.interval_ms);
  }
  poll();
})();
"""
