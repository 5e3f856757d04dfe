// The researcher dashboard: experiments and their status; for the selected one the budget,
// the labelling figures from /stats, labels over time (from the JSONL export), answer times,
// and the agent's learning curves (from /metrics). Refreshes every few seconds.

import { ApiError, NetworkError, client, tokenStore } from "./api.js";
import { barChart, lineChart } from "./charts.js";

// ?refresh=SECONDS sets how often the figures are fetched again (default 5).
const REFRESH_MS = 1000 * (Number(new URLSearchParams(location.search).get("refresh")) || 5);
const $ = (id) => document.getElementById(id);
const tokens = tokenStore("ubp2.researcher.token");
const api = client(() => tokens.get());

const view = {
  experiments: [],
  selected: null,
  stats: null,
  labelsSeen: null, // labels_total + labels_undone when the export was last read
  timer: null,
  charts: null,
};

// --- signing in ----------------------------------------------------------------------------

function showSignIn(reason = "") {
  clearTimeout(view.timer);
  $("app").hidden = true;
  $("sign-out").hidden = true;
  $("signin").hidden = false;
  $("signin-reason").textContent = reason;
  document.body.dataset.state = "signin";
  $("token").focus();
}

async function signIn(token) {
  tokens.set(token);
  try {
    await api.get("/api/researcher/experiments");
  } catch (err) {
    if (err instanceof NetworkError || err.transient) {
      setTimeout(() => signIn(token), REFRESH_MS);
      $("signin-reason").textContent = "The service cannot be reached; trying again…";
      return;
    }
    tokens.clear();
    showSignIn(err.status === 401 ? "This token is not valid." : err.message);
    return;
  }
  $("signin").hidden = true;
  $("app").hidden = false;
  $("sign-out").hidden = false;
  document.body.dataset.state = "ready";
  refresh();
}

// --- refreshing ----------------------------------------------------------------------------

async function refresh() {
  clearTimeout(view.timer);
  try {
    view.experiments = (await api.get("/api/researcher/experiments")).data;
    renderExperiments();
    const wanted = Number(new URLSearchParams(location.hash.slice(1)).get("experiment"));
    const chosen =
      view.experiments.find((e) => e.id === (view.selected ?? wanted)) || view.experiments[0];
    if (chosen) await loadExperiment(chosen.id);
    $("experiment").hidden = !chosen;
    $("connection").hidden = true;
    $("updated").textContent = `updated ${new Date().toLocaleTimeString()}`;
    document.body.dataset.refreshed = String(Date.now());
  } catch (err) {
    if (err instanceof ApiError && err.status === 401) {
      showSignIn("Your sign-in has expired; sign in again.");
      return;
    }
    $("connection").hidden = false;
    $("connection").textContent =
      err instanceof NetworkError || err.transient ? "Connection lost · retrying" : err.message;
  } finally {
    if (tokens.get()) view.timer = setTimeout(refresh, REFRESH_MS);
  }
}

async function loadExperiment(id) {
  const changed = view.selected !== id;
  view.selected = id;
  if (changed) view.labelsSeen = null;
  const [stats, metrics] = await Promise.all([
    api.get(`/api/researcher/experiments/${id}/stats`).then((r) => r.data),
    api.get(`/api/researcher/experiments/${id}/metrics`).then((r) => r.data),
  ]);
  view.stats = stats;
  renderStats(stats);
  renderLearning(metrics);
  const seen = stats.labels_total + stats.labels_undone;
  if (seen !== view.labelsSeen) {
    renderLabelsOverTime(await labelTimes(id));
    view.labelsSeen = seen;
  }
  renderExperiments();
}

/** Standing labels over time, cumulative: {t: [s], labels: [n]} (the service subsamples). */
async function labelTimes(id) {
  const { data } = await api.get(`/api/researcher/experiments/${id}/labels/timeline?points=400`);
  return data;
}

// --- drawing -------------------------------------------------------------------------------

function renderExperiments() {
  const list = $("experiments");
  list.replaceChildren(
    ...view.experiments.map((exp) => {
      const item = document.createElement("li");
      const button = document.createElement("button");
      button.type = "button";
      button.dataset.experimentId = exp.id;
      button.setAttribute("aria-current", String(exp.id === view.selected));
      const name = Object.assign(document.createElement("span"), {
        className: "name",
        textContent: exp.name,
      });
      const badge = Object.assign(document.createElement("span"), {
        className: `badge ${exp.status}`,
        textContent: exp.status,
      });
      const count = Object.assign(document.createElement("span"), {
        className: "count",
        textContent: `${exp.labels_count} / ${exp.budget} labels · ${exp.task}`,
      });
      button.append(name, badge, count);
      button.addEventListener("click", () => select(exp.id));
      item.append(button);
      return item;
    }),
  );
  $("no-experiments").hidden = view.experiments.length > 0;
}

async function select(id) {
  history.replaceState(null, "", `#experiment=${id}`);
  view.selected = id;
  view.labelsSeen = null;
  await refresh();
}

const pct = (x) => (x === null || x === undefined ? "–" : `${(100 * x).toFixed(1)} %`);
const num = (x, digits = 0) => (x === null || x === undefined ? "–" : x.toFixed(digits));
const seconds = (ms) => (ms === null ? "–" : `${(ms / 1000).toFixed(1)} s`);

function renderStats(s) {
  const exp = s.experiment;
  $("exp-title").textContent = exp.name;
  $("exp-status").textContent = exp.status;
  $("exp-status").className = `badge ${exp.status}`;
  $("exp-meta").textContent = `${exp.task} · ${exp.method} · ${exp.redundancy} label(s) per pair`;
  const share = exp.budget ? s.budget_spent / exp.budget : 0;
  $("budget-fill").style.width = `${Math.min(100, 100 * share).toFixed(1)}%`;
  $("budget-bar").setAttribute("aria-valuemax", exp.budget);
  $("budget-bar").setAttribute("aria-valuenow", s.budget_spent);
  $("budget-text").textContent =
    `${s.budget_spent} of ${exp.budget} spent · ${s.budget_remaining} left`;
  const byStatus = s.pairs_by_status;
  const biased = s.position_bias_p !== null && s.position_bias_p < 0.05;
  const tiles = [
    ["Queue depth", `${s.queue_depth}`, "pairs ready for annotators"],
    [
      "Pairs",
      `${s.pairs_total}`,
      `${byStatus.pending} pending · ${byStatus.leased} leased · ${byStatus.labelled} done`,
    ],
    ["Labels last hour", `${s.labels_last_hour}`, `${num(s.labels_per_hour, 0)} per hour overall`],
    ["Median answer time", seconds(s.median_answer_ms), `${s.annotators} annotator(s)`],
    ["Skip rate", pct(s.skip_rate), `${s.labels_undone} undone`],
    ["Equal rate", pct(s.equal_rate), ""],
    [
      "Left chosen",
      pct(s.left_rate),
      s.position_bias_p === null ? "no decisive answers yet" : `bias p = ${s.position_bias_p.toFixed(3)}`,
      biased,
    ],
    [
      "Annotator agreement",
      pct(s.annotator_agreement),
      `over ${s.annotator_agreement_pairs} pair(s)`,
    ],
    ["Teacher agreement", pct(s.teacher_agreement), `over ${s.teacher_agreement_pairs} gold pair(s)`],
    [
      "Pair → label",
      s.median_pair_to_label_s === null ? "–" : `${s.median_pair_to_label_s.toFixed(0)} s`,
      "median wait",
    ],
    ["Labels", `${s.labels_total}`, "standing (not undone)"],
    ["Pairs retired", `${byStatus.retired}`, "by the agent"],
  ];
  $("tiles").replaceChildren(
    ...tiles.map(([term, value, note, alert]) => {
      const box = document.createElement("div");
      if (alert) box.className = "alert";
      const dt = Object.assign(document.createElement("dt"), { textContent: term });
      const dd = Object.assign(document.createElement("dd"), { textContent: value + " " });
      dd.append(Object.assign(document.createElement("small"), { textContent: note }));
      box.append(dt, dd);
      return box;
    }),
  );
  const bins = Object.keys(s.answer_ms_histogram).map(secondsBin);
  charts().answer(bins).update([bins.map((_, i) => i), Object.values(s.answer_ms_histogram)]);
}

/** "1000-2000" → "1–2", "34000+" → "34+" (seconds). */
function secondsBin(key) {
  return key.replace(/\d+/g, (ms) => String(Number(ms) / 1000)).replace("-", "–");
}

function renderLabelsOverTime(timeline) {
  if (!timeline.t.length) {
    charts().labels.update(null, "No labels yet.");
    return;
  }
  charts().labels.update([timeline.t, timeline.labels]);
}

function renderLearning(records) {
  const steps = records.map((r) => r.env_step);
  const column = (key) => records.map((r) => (typeof r.data[key] === "number" ? r.data[key] : null));
  const none = "The agent has not reported metrics yet.";
  if (!records.length) {
    charts().learning.update(null, none);
    charts().beta.update(null, none);
    return;
  }
  charts().learning.update([steps, column("success"), column("reward_accuracy")]);
  charts().beta.update([steps, column("beta_r"), column("beta_d"), column("beta_v")]);
}

function charts() {
  if (view.charts) return view.charts;
  const answer = {};
  view.charts = {
    labels: lineChart($("chart-labels"), {
      x: "time",
      time: true,
      series: [{ label: "labels collected" }],
      y: { label: "labels" },
    }),
    learning: lineChart($("chart-learning"), {
      x: "environment steps",
      series: [{ label: "success" }, { label: "reward accuracy" }],
      y: { label: "rate", range: [0, 1] },
    }),
    beta: lineChart($("chart-beta"), {
      x: "environment steps",
      series: [{ label: "β_r" }, { label: "β_d" }, { label: "β_v" }],
      y: { label: "β" },
    }),
    // Its bins come with the first stats; made then.
    answer: (bins) => {
      if (!answer.chart) {
        answer.chart = barChart($("chart-answer"), {
          bins,
          label: "labels",
          xLabel: "answer time (s)",
        });
      }
      return answer.chart;
    },
  };
  return view.charts;
}

// --- export --------------------------------------------------------------------------------

async function download(format) {
  const exp = view.stats?.experiment;
  if (!exp) return;
  try {
    const { response } = await api.get(`/api/researcher/experiments/${exp.id}/labels.${format}`, {
      raw: true,
    });
    const blob = await response.blob();
    const link = document.createElement("a");
    link.href = URL.createObjectURL(blob);
    link.download = `${exp.name}-labels.${format}`;
    document.body.append(link);
    link.click();
    link.remove();
    setTimeout(() => URL.revokeObjectURL(link.href), 10_000);
  } catch (err) {
    $("notice").textContent = `The export failed: ${err.message}`;
  }
}

// --- wiring --------------------------------------------------------------------------------

$("signin-form").addEventListener("submit", (e) => {
  e.preventDefault();
  signIn($("token").value.trim());
});
$("sign-out").addEventListener("click", () => {
  tokens.clear();
  location.reload();
});
for (const button of document.querySelectorAll("button.export")) {
  button.addEventListener("click", () => download(button.dataset.format));
}
document.addEventListener("visibilitychange", () => {
  if (document.visibilityState === "visible" && tokens.get()) refresh();
});

if (tokens.get()) signIn(tokens.get());
else showSignIn();
