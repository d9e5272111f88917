// Plots with axes, labels and hover values, on uPlot (vendored, MIT): a line chart (B_t and
// E_t per portion, a policy's history) and a grouped bar chart (bound and test risk per
// candidate). Every chart resizes with its container and is empty-safe.
'use strict';
(() => {
  const RC = window.RC;
  RC.colors = ['#2563eb', '#dc2626', '#059669', '#d97706', '#7c3aed', '#0891b2', '#db2777', '#4b5563'];

  function width(el) {
    return Math.max(280, Math.floor(el.getBoundingClientRect().width || el.clientWidth || 600));
  }
  function resizeWith(el, plot, height) {
    if (!window.ResizeObserver) return;
    let last = width(el);
    new ResizeObserver(() => {
      const w = width(el);
      if (w !== last) { last = w; plot.setSize({ width: w, height }); }
    }).observe(el);
  }
  const axisFont = '12px system-ui, sans-serif';
  const axis = (label, extra) => Object.assign({
    label, labelSize: 18, labelFont: 'bold 12px system-ui, sans-serif', font: axisFont,
    stroke: '#475569', grid: { stroke: '#e2e8f0', width: 1 }, ticks: { stroke: '#cbd5e1', width: 1 },
  }, extra || {});

  /**
   * A line chart in `el`: x values `x`, `series` = [{label, values, color?, dash?, scale?,
   * kind?}] (`kind`: the RC.num format of its hover values, 'unit' by default; a bound's is
   * directed, 'unit+' or 'ret-', as in the tables), axis labels, `y2` = {label, scale} for
   * a second y axis on the right, `time`: x are unix seconds. Points are drawn (portions
   * are few). Returns the uPlot, or null (with a note) when there is nothing to draw.
   */
  RC.lineChart = function lineChart(el, { x, series, xLabel, yLabel, y2, time = false, height = 280, xFmt, yRange }) {
    RC.clear(el);
    if (!x.length || !series.some(s => s.values.some(v => v !== null && v !== undefined))) {
      el.append(RC.h('p', { class: 'empty' }, 'Nothing to plot.'));
      return null;
    }
    el.classList.add('chart');
    const opts = {
      width: width(el), height,
      scales: Object.assign({ x: time ? { time } : { time, range: (u, lo, hi) => [lo - 0.5, hi + 0.5] } }, yRange ? { y: { range: yRange } } : {}),
      legend: { live: true },
      cursor: { points: { size: 8 } },
      axes: [
        // Non-time x (portion indices): ticks exactly at the data's x values.
        axis(xLabel, time ? {} : { splits: () => x, values: (u, vals) => vals.map(xFmt || String) }),
        axis(yLabel, { size: 60 }),
      ],
      series: [
        { label: xLabel, value: (u, v) => (v === null || v === undefined ? '—' : xFmt ? xFmt(v) : time ? RC.time(new Date(v * 1000).toISOString()) : String(v)) },
        ...series.map((s, i) => ({
          label: s.label,
          scale: s.scale || 'y',
          stroke: s.color || RC.colors[i % RC.colors.length],
          width: 2,
          dash: s.dash,
          spanGaps: true,
          // `markers`: points only (gate verdicts), drawn large over the lines.
          points: s.markers ? { show: true, size: 12, width: 2, fill: s.color } : { show: true, size: 6 },
          paths: s.markers ? () => null : undefined,
          value: (u, v) => RC.num(v, s.kind || 'unit'),
        })),
      ],
    };
    // A right-hand axis: its own scale (y2.scale), or the left scale relabelled (y2.values).
    if (y2) opts.axes.push(axis(y2.label, Object.assign({ scale: y2.scale || 'y', side: 1, size: 70, grid: { show: false } },
      y2.values ? { values: (u, vals) => vals.map(y2.values) } : {})));
    const plot = new window.uPlot(opts, [x, ...series.map(s => s.values)], el);
    resizeWith(el, plot, height);
    return plot;
  };

  /**
   * A grouped bar chart in `el`: categories `labels` on x, `groups` = [{label, values,
   * color?, kind?}] side by side in each category (`kind` as a line chart's series'), y from 0.
   * Where a category is narrower than its longest label (a phone's width), the labels are
   * slanted and the axis made tall enough for them, so that they do not run into each other:
   * each ends at its tick and runs down to the left (uPlot's positive `rotate`), so that the
   * last one stays inside the chart and the first one runs under the y axis.
   */
  RC.barChart = function barChart(el, { labels, groups, yLabel, height = 280 }) {
    RC.clear(el);
    if (!labels.length) {
      el.append(RC.h('p', { class: 'empty' }, 'Nothing to plot.'));
      return null;
    }
    el.classList.add('chart');
    const n = groups.length;
    const bars = window.uPlot.paths.bars;
    const xs = labels.map((_, i) => i);
    const longest = Math.max(...labels.map(l => String(l).length));
    // ≈ 7 px a character of the 12 px axis font; 80 px of the width is the y axis.
    const crowded = u => (u.width - 80) / labels.length < longest * 7 + 8;
    const opts = {
      width: width(el), height,
      scales: { x: { time: false, range: [-0.5, labels.length - 0.5] }, y: { range: (u, lo, hi) => [0, hi > 0 ? hi * 1.1 : 1] } },
      legend: { live: true },
      cursor: { points: { show: false } },
      axes: [
        axis('', {
          splits: () => xs, values: (u, vals) => vals.map(v => labels[v] ?? ''), grid: { show: false },
          rotate: u => (crowded(u) ? 40 : 0), size: u => (crowded(u) ? 24 + Math.ceil(longest * 4.6) : 50),
        }),
        axis(yLabel, { size: 60 }),
      ],
      series: [
        { label: 'candidate', value: (u, v) => (v === null || v === undefined ? '—' : labels[v] ?? '') },
        ...groups.map((g, i) => ({
          label: g.label,
          fill: (g.color || RC.colors[i % RC.colors.length]) + 'cc',
          stroke: g.color || RC.colors[i % RC.colors.length],
          width: 1,
          // Each group's bars start at x − 0.4 + i·w (w = 0.8/n, in category units).
          paths: bars({ disp: { x0: { unit: 1, values: () => xs.map(x => x - 0.4 + (0.8 / n) * i) }, size: { unit: 1, values: () => xs.map(() => (0.8 / n) * 0.92) } } }),
          points: { show: false },
          value: (u, v) => RC.num(v, g.kind || 'unit'),
        })),
      ],
    };
    const plot = new window.uPlot(opts, [xs, ...groups.map(g => g.values)], el);
    resizeWith(el, plot, height);
    return plot;
  };
})();
