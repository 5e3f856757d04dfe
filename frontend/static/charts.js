// Plots for the dashboard, drawn by uPlot (npm package `uplot`, served from /vendor/uplot/;
// loaded as a classic script that defines the global `uPlot`).

// Okabe–Ito colours: told apart with the common colour-vision deficiencies.
export const COLOURS = ["#0072B2", "#D55E00", "#009E73", "#CC79A7", "#E69F00", "#56B4E9"];

const LEGEND_PX = 26;
const AXIS = { stroke: "#1b1f24", grid: { stroke: "#e3e6ea" }, ticks: { stroke: "#c9ced6" } };

/** One uPlot chart that fills `el` and follows its size; `update(data)` redraws it. */
class Chart {
  constructor(el, options) {
    this.el = el;
    this.options = options;
    this.plot = null;
    new ResizeObserver(() => this.resize()).observe(el);
  }

  /** uPlot's height is the plot's; its legend goes below, inside the same box. */
  size() {
    const legend = this.options.legend?.show === false ? 0 : LEGEND_PX;
    return {
      width: Math.max(200, this.el.clientWidth),
      height: Math.max(100, this.el.clientHeight - legend),
    };
  }

  resize() {
    if (this.plot) this.plot.setSize(this.size());
  }

  /** `data`: uPlot's columns, [xs, ys1, ys2, ...]; `empty`: a sentence shown instead. */
  update(data, empty = "") {
    if (typeof uPlot === "undefined") {
      empty = "The charting library is not installed: run `npm ci` in frontend/.";
    }
    if (empty) {
      this.plot?.destroy();
      this.plot = null;
      this.el.innerHTML = "";
      const note = document.createElement("p");
      note.className = "empty";
      note.textContent = empty;
      this.el.append(note);
      return;
    }
    if (!this.plot) {
      this.el.innerHTML = "";
      this.plot = new uPlot({ ...this.options, ...this.size() }, data, this.el);
    } else {
      this.plot.setData(data);
    }
  }
}

/** Lines over a numeric or time x axis. `series`: [{label, scale?}] after the x series. */
export function lineChart(el, { x, series, y = {}, time = false, y2 = null }) {
  const axes = [
    { ...AXIS, label: x },
    { ...AXIS, label: y.label, size: 50 },
  ];
  const scales = { x: { time }, y: y.range ? { range: y.range } : {} };
  if (y2) {
    axes.push({ ...AXIS, label: y2.label, scale: "y2", side: 1, grid: { show: false }, size: 50 });
    scales.y2 = {};
  }
  return new Chart(el, {
    scales,
    axes,
    legend: { live: false },
    cursor: { drag: { x: false, y: false } },
    series: [
      { label: x },
      ...series.map((s, i) => ({
        label: s.label,
        scale: s.scale || "y",
        stroke: COLOURS[i % COLOURS.length],
        width: 2,
        spanGaps: true,
        points: { show: false },
      })),
    ],
  });
}

/** Bars over named bins. */
export function barChart(el, { bins, label, xLabel }) {
  return new Chart(el, {
    scales: { x: { time: false, range: [-0.5, bins.length - 0.5] }, y: { range: (u, min, max) => [0, Math.max(1, max)] } },
    axes: [
      {
        ...AXIS,
        label: xLabel,
        splits: () => bins.map((_, i) => i),
        values: (u, splits) => splits.map((v) => bins[v] ?? ""),
      },
      { ...AXIS, label, size: 50 },
    ],
    legend: { show: false },
    cursor: { drag: { x: false, y: false } },
    series: [
      {},
      {
        label,
        stroke: COLOURS[0],
        fill: COLOURS[0] + "cc",
        paths: typeof uPlot === "undefined" ? undefined : uPlot.paths.bars({ size: [0.8, 80] }),
        points: { show: false },
      },
    ],
  });
}
