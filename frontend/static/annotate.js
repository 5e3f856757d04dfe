// The annotator page: sign in, watch two clips frame-locked, answer with keys or buttons.
//
// Pairs held by this tab form `session.queue`: queue[0] is on screen, queue[1] is the next
// pair, already fetched and its clips preloading in the hidden deck, so an answer shows the
// next pair at once. Answers go through the Outbox (kept and retried with their submission
// id until the service has them).

import { ApiError, NetworkError, client, submissionId, tokenStore } from "./api.js";
import { Outbox } from "./outbox.js";
import { Deck, PairPlayer } from "./player.js";

const WAIT_POLL_MS = 2000;
const BUDGET_POLL_MS = 15000;
const RETRY_MS = 2000;
const PROGRESS_POLL_MS = 30000;
const ANSWER_KEYS = {
  ArrowLeft: "left",
  ArrowRight: "right",
  ArrowDown: "equal",
  "=": "equal",
  s: "skip",
  S: "skip",
};
const SPEEDS = [0.25, 0.5, 0.75, 1, 1.5, 2];
const STATES = {
  waiting: [
    "The agent is preparing new queries…",
    "New pairs show up here by themselves; this page checks every few seconds.",
  ],
  budget_reached: [
    "All labels collected",
    "This study has all the answers it asked for. Thank you! You may close this tab.",
  ],
  too_many_leases: [
    "You hold the most pairs at once",
    "Other tabs of yours hold pairs; answer those first. This page checks again shortly.",
  ],
  offline: [
    "Lost connection to the service",
    "Your answers are kept in this tab and are sent when the service is back. Retrying…",
  ],
  loading: ["Loading the next pair…", ""],
};

const $ = (id) => document.getElementById(id);
const params = new URLSearchParams(location.search);
const experimentId = params.has("experiment") ? Number(params.get("experiment")) : null;
const tokens = tokenStore("ubp2.annotator.token");
const api = client(() => tokens.get());

// What the page measured, for people and for the browser tests: one entry per answer.
const telemetry = { answers: [], shown: 0, sent: 0, now: () => pageState() };
window.ubp2 = telemetry;

let lastFrame = -1; // the frame last drawn in the position display
const decks = [new Deck($("left-0"), $("right-0")), new Deck($("left-1"), $("right-1"))];
const player = new PairPlayer(decks, renderPosition);
const session = {
  account: null,
  outbox: null,
  queue: [],
  shownAt: null,
  sentLabels: [],
  fetching: false,
  pollTimer: null,
  online: true,
  answeredHere: 0,
  lastHour: null,
  undoUntil: 0, // performance.now() after which the last stored label is final
};

// --- signing in ----------------------------------------------------------------------------

function showSignIn(reason = "") {
  setState("signin");
  $("signin").hidden = false;
  $("work").hidden = true;
  $("status").hidden = true;
  $("sign-out").hidden = true;
  $("signin-reason").textContent = reason;
  $("token").focus();
}

async function signIn(token) {
  tokens.set(token);
  let me;
  try {
    me = (await api.get("/api/annotator/me")).data;
  } catch (err) {
    if (err instanceof NetworkError || err.transient) {
      showStatus("offline");
      setTimeout(() => signIn(token), RETRY_MS);
      return;
    }
    tokens.clear();
    showSignIn(
      err.status === 401 ? "This token is not valid: check it, or ask for a new one." : err.message,
    );
    return;
  }
  if (session.account && session.account.id !== me.annotator.id) {
    session.queue = []; // those leases belong to the other account
    for (const deck of decks) deck.clear();
  }
  session.account = me.annotator;
  session.lastHour = me.labels_last_hour;
  $("signin").hidden = true;
  $("who").textContent = `${me.annotator.name}`;
  $("sign-out").hidden = false;
  if (!session.outbox || session.outbox.storageKey !== outboxKey(me.annotator.id)) {
    session.outbox = new Outbox(outboxKey(me.annotator.id), sendAnswer, outboxEvents);
  }
  session.outbox.retryNow();
  renderProgress();
  if (session.queue.length) display(session.queue[0]);
  else showStatus("loading");
  refill();
}

const outboxKey = (accountId) => `ubp2.outbox.${accountId}`;

function expired() {
  session.outbox?.pause();
  clearTimeout(session.pollTimer);
  tokens.clear();
  const kept = session.outbox?.size || 0;
  showSignIn(
    "Your sign-in has expired or your account was deactivated. Sign in again to go on." +
      (kept ? ` Your ${kept} unsent answer(s) are kept and are sent once you are back.` : ""),
  );
}

// --- fetching pairs ------------------------------------------------------------------------

/** Hold two pairs: the one on screen and the next. One request at a time. */
function refill() {
  clearTimeout(session.pollTimer);
  if (!session.account || !tokens.get() || session.fetching || session.queue.length >= 2) return;
  session.fetching = true;
  (async () => {
    try {
      while (session.queue.length < 2) {
        const held = [...session.queue.map((p) => p.pair_id), ...session.outbox.pairIds()];
        const { data } = await api.post("/api/annotator/next", {
          exclude: [...new Set(held)].slice(-20),
          experiment_id: experimentId,
        });
        markOnline();
        if (data.state !== "pair") {
          idle(data.state);
          break;
        }
        if (session.queue.some((p) => p.pair_id === data.pair.pair_id)) {
          schedule(WAIT_POLL_MS); // held already (an undo raced this request): ask again later
          break;
        }
        session.queue.push(data.pair);
        queueChanged();
      }
    } catch (err) {
      failed(err);
      if (tokens.get()) schedule(RETRY_MS);
    } finally {
      session.fetching = false;
    }
  })();
}

function idle(state) {
  schedule(state === "budget_reached" ? BUDGET_POLL_MS : WAIT_POLL_MS);
  if (state === "budget_reached" && session.queue.length) {
    // The pairs still held cannot be answered any more: the service would refuse the labels.
    session.queue = [];
    for (const deck of decks) deck.clear();
  }
  if (!session.queue.length) showStatus(state);
}

function schedule(ms) {
  clearTimeout(session.pollTimer);
  session.pollTimer = setTimeout(refill, ms);
}

function failed(err) {
  if (err instanceof ApiError && err.status === 401) expired();
  else if (err instanceof NetworkError || err.transient) markOffline();
  else notice(err.message);
}

// --- showing pairs -------------------------------------------------------------------------

function queueChanged() {
  const [current, next] = session.queue;
  if (current && player.active?.pair !== current) display(current);
  if (next) {
    const spare = decks.find((d) => d !== player.active);
    if (spare.pair !== next) spare.load(next);
  }
}

/** Put `pair` on screen; `entry` is the telemetry of the answer that led here, if any. */
function display(pair, entry = null) {
  const next = session.queue[1];
  const deck =
    decks.find((d) => d.pair === pair) ||
    decks.find((d) => d !== player.active && d.pair !== next) ||
    decks.find((d) => d !== player.active);
  if (deck.pair !== pair) deck.load(pair);
  const prefetched = deck.ready;
  session.shownAt = null;
  if (entry) {
    entry.pairId = pair.pair_id;
    entry.prefetched = prefetched;
    watchFirstFrames(deck, entry);
  }
  renderPair(pair);
  setState("pair");
  $("status").hidden = true;
  $("work").hidden = false;
  const playing = player.show(deck);
  if (entry && playing) playing.then((t) => (entry.playingAt = t));
  deck.whenReady().then(() => {
    if (session.queue[0] === pair && session.shownAt === null) session.shownAt = performance.now();
  });
  telemetry.shown += 1;
}

function watchFirstFrames(deck, entry) {
  if (!("requestVideoFrameCallback" in HTMLVideoElement.prototype)) return;
  let left = 2;
  for (const video of deck.videos) {
    video.requestVideoFrameCallback((now) => {
      entry.firstFrameAt = Math.max(entry.firstFrameAt || 0, now);
      left -= 1;
      if (!left) entry.bothFramesAt = entry.firstFrameAt;
    });
  }
}

function pageState() {
  const [current, next] = session.queue;
  const spare = decks.find((d) => d !== player.active);
  return {
    state: document.body.dataset.state,
    pairId: current?.pair_id ?? null,
    leftClipId: current?.left.clip_id ?? null,
    playable: session.shownAt !== null,
    nextPairId: next?.pair_id ?? null,
    nextReady: Boolean(next && spare?.pair === next && spare.ready),
    pending: session.outbox?.size ?? 0,
    sending: Boolean(session.outbox?.inFlight), // the oldest answer is on the wire now
    online: session.online,
  };
}

function renderPair(pair) {
  $("experiment-name").textContent = pair.experiment.name;
  $("task").textContent =
    pair.experiment.description || "Which clip shows the robot doing the task better?";
  const work = $("work");
  work.dataset.pairId = pair.pair_id;
  work.dataset.leftClipId = pair.left.clip_id;
  work.dataset.rightClipId = pair.right.clip_id;
  for (const id of ["left-frame", "right-frame"]) {
    $(id).style.aspectRatio = `${pair.left.width} / ${pair.left.height}`;
  }
  $("scrub").max = Math.min(pair.left.frame_count, pair.right.frame_count) - 1;
  lastFrame = -1;
}

function renderPosition({ frame, frameCount, playing }) {
  renderUndo();
  $("play").firstChild.textContent = playing ? "Pause " : "Play ";
  const pair = player.active?.pair;
  if (!pair || frame === lastFrame) return;
  lastFrame = frame;
  if (document.activeElement !== $("scrub") || playing) $("scrub").value = frame;
  $("frame").textContent = `frame ${frame + 1} / ${frameCount}`;
  $("left-step").textContent = envStep(pair.left, frame);
  $("right-step").textContent = envStep(pair.right, frame);
}

/** The environment step a frame shows. The pair view gives the clip's first step; with its
 *  last step (`env_step_end`, when the service sends it) the step of every frame follows. */
function envStep(clip, frame) {
  if (clip.env_step_end === undefined) return `· starts at env step ${clip.env_step_start}`;
  const perFrame = (clip.env_step_end - clip.env_step_start) / clip.frame_count;
  return `· env step ${Math.round(clip.env_step_start + frame * perFrame)}`;
}

function showStatus(state) {
  setState(state);
  const [title, text] = STATES[state];
  $("status-title").textContent = title;
  $("status-text").textContent = text;
  $("status").hidden = false;
  $("work").hidden = true;
  $("signin").hidden = true;
  player.active?.videos.forEach((v) => v.pause());
}

function setState(state) {
  document.body.dataset.state = state;
}

// --- answering -----------------------------------------------------------------------------

function answer(choice, at) {
  if (document.body.dataset.state !== "pair" || !session.queue.length) return;
  if (session.shownAt === null) {
    notice("The clips are still loading.");
    return;
  }
  const pair = session.queue.shift();
  const answerMs = Math.max(0, Math.round(at - session.shownAt));
  session.shownAt = null;
  session.outbox.add({
    submission_id: submissionId(),
    pair_id: pair.pair_id,
    choice,
    left_clip_id: pair.left.clip_id,
    answer_ms: answerMs,
    pair,
  });
  session.answeredHere += 1;
  renderProgress();
  const entry = { keyAt: at, choice };
  telemetry.answers.push(entry);
  if (session.queue.length) display(session.queue[0], entry);
  else showStatus(session.online ? "loading" : "offline");
  refill();
}

function sendAnswer(item) {
  const { pair, ...body } = item;
  return api.post("/api/annotator/labels", body).then((r) => r.data);
}

const outboxEvents = {
  sent(item, label) {
    markOnline();
    if (!session.sentLabels.includes(label.id)) session.sentLabels.push(label.id);
    // The label says how long it may be undone (final_at); the service's clock is not ours,
    // so count the window from now, less a margin for the trip back.
    session.undoUntil = performance.now() + 1000 * (label.final_at - label.created_at) - 1500;
    telemetry.sent += 1;
    progressSoon();
    refill(); // learns at once when that label used up the budget
  },
  rejected(item, err) {
    notice(`Your answer to pair ${item.pair_id} was not used: ${err.message}`);
  },
  offline: () => markOffline(),
  online: () => markOnline(),
  unauthorized: () => expired(),
  change: () => renderPending(),
};

async function undo() {
  if (!session.account) return;
  const local = session.outbox.takeBackLast();
  if (local) {
    session.queue.unshift(local.pair);
    session.answeredHere -= 1;
    renderProgress();
    queueChanged();
    notice("Answer taken back: answer this pair again.");
    return;
  }
  if (session.outbox.size) {
    notice("Your last answer is on its way to the service; try undo again in a moment.");
    return;
  }
  const labelId = session.sentLabels.at(-1);
  try {
    const { data } = await api.post(
      "/api/annotator/labels/undo",
      labelId === undefined ? {} : { label_id: labelId },
    );
    markOnline();
    session.sentLabels.pop();
    session.undoUntil = 0; // an older label's window is unknown here; the service decides
    session.answeredHere -= 1;
    renderProgress();
    if (data.pair) {
      session.queue = [data.pair, ...session.queue.filter((p) => p.pair_id !== data.pair.pair_id)];
      queueChanged();
      notice("Your last answer was undone: answer this pair again.");
    } else {
      notice("Your last answer was undone.");
    }
  } catch (err) {
    if (err instanceof ApiError && (err.status === 409 || err.status === 404)) notice(err.message);
    else failed(err);
  }
}

// --- connection and progress ---------------------------------------------------------------

function markOffline() {
  if (session.online) session.online = false;
  if (!session.queue.length && document.body.dataset.state !== "signin") showStatus("offline");
  renderPending();
}

function markOnline() {
  if (session.online) return;
  session.online = true;
  session.outbox?.retryNow();
  if (document.body.dataset.state === "offline") {
    if (session.queue.length) display(session.queue[0]);
    else showStatus("loading");
  }
  renderPending();
  refill();
}

function renderPending() {
  const pending = session.outbox?.size || 0;
  document.body.dataset.pending = pending;
  document.body.dataset.online = session.online;
  const pill = $("connection");
  pill.hidden = session.online && !pending;
  pill.classList.toggle("warn", !session.online);
  pill.textContent = session.online
    ? `sending ${pending} answer(s)…`
    : `Connection lost · ${pending} answer(s) kept, retrying`;
  renderUndo();
}

function renderUndo() {
  const pending = session.outbox?.size || 0;
  const canUndo = pending > 0 || (session.sentLabels.length > 0 && performance.now() < session.undoUntil);
  if ($("undo").disabled === canUndo) $("undo").disabled = !canUndo;
}

function renderProgress() {
  const hour = session.lastHour === null ? "" : ` · ${session.lastHour} in the last hour`;
  $("progress").textContent = `${session.answeredHere} answered here${hour}`;
}

let progressTimer = null;
function progressSoon() {
  if (progressTimer === null) progressTimer = setTimeout(pollProgress, 2000);
}

async function pollProgress() {
  clearTimeout(progressTimer);
  progressTimer = null;
  if (!session.account || !tokens.get()) return;
  try {
    const me = (await api.get("/api/annotator/me")).data;
    session.lastHour = me.labels_last_hour;
    renderProgress();
  } catch (err) {
    if (err instanceof ApiError && err.status === 401) expired();
  }
}

let noticeTimer = null;
function notice(text) {
  $("notice").textContent = text;
  clearTimeout(noticeTimer);
  noticeTimer = setTimeout(() => ($("notice").textContent = ""), 8000);
}

// --- keys and buttons ----------------------------------------------------------------------

function onKey(event) {
  if (event.ctrlKey || event.metaKey || event.altKey) return;
  if (event.target.closest?.("#signin") || document.body.dataset.state === "signin") return;
  if ((event.key === "u" || event.key === "U") && !event.repeat) {
    undo(); // also from the waiting and budget states: the last answer may be taken back
    event.preventDefault();
    return;
  }
  if ($("work").hidden) return;
  const at = event.timeStamp;
  const choice = ANSWER_KEYS[event.key];
  let handled = true;
  if (choice) {
    if (!event.repeat) answer(choice, at);
  } else if (event.key === " ") {
    player.toggle();
  } else if (event.key === ",") {
    player.step(-1);
  } else if (event.key === ".") {
    player.step(1);
  } else if (event.key === "[" || event.key === "]") {
    changeSpeed(event.key === "]" ? 1 : -1);
  } else {
    handled = false;
  }
  if (handled) event.preventDefault();
}

function changeSpeed(delta) {
  const i = SPEEDS.indexOf(player.rate) + delta;
  if (i < 0 || i >= SPEEDS.length) return;
  $("speed").value = String(SPEEDS[i]);
  player.setRate(SPEEDS[i]);
}

function wire() {
  // Capture: the keys mean the same wherever the focus is (scrubber and speed menu included).
  document.addEventListener("keydown", onKey, true);
  for (const button of document.querySelectorAll("button.answer")) {
    button.addEventListener("click", (e) => answer(button.dataset.choice, e.timeStamp));
  }
  $("undo").addEventListener("click", undo);
  $("play").addEventListener("click", () => player.toggle());
  $("back").addEventListener("click", () => player.step(-1));
  $("forward").addEventListener("click", () => player.step(1));
  $("scrub").addEventListener("input", () => player.seekFrame(Number($("scrub").value)));
  $("speed").addEventListener("change", () => player.setRate(Number($("speed").value)));
  $("signin-form").addEventListener("submit", (e) => {
    e.preventDefault();
    signIn($("token").value.trim());
  });
  $("sign-out").addEventListener("click", () => {
    tokens.clear();
    location.reload();
  });
  for (const deck of decks) {
    for (const video of deck.videos) {
      video.addEventListener("error", () => {
        if (deck === player.active) {
          notice("A clip could not be loaded; press S to skip this pair, or reload the page.");
        }
      });
    }
  }
  window.addEventListener("online", () => {
    session.outbox?.retryNow();
    refill();
  });
  setInterval(pollProgress, PROGRESS_POLL_MS);
}

wire();
renderPending();
if (tokens.get()) signIn(tokens.get());
else showSignIn();
