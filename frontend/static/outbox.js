// Answers waiting to reach the service. Each keeps its submission id across retries and page
// reloads (sessionStorage), so a lost connection never loses an answer and the service never
// counts one twice: it answers a repeated submission id with the label it already stored.

import { ApiError, NetworkError } from "./api.js";

const BACKOFF_MS = [250, 500, 1000, 2000, 4000];

export class Outbox {
  /**
   * @param {string} storageKey  sessionStorage key (one per account)
   * @param {(item) => Promise<object>} send  posts one answer; resolves to the stored label
   * @param {object} on  callbacks: sent(item, label), rejected(item, error), offline(error),
   *   online(), unauthorized(error), change()
   */
  constructor(storageKey, send, on) {
    this.storageKey = storageKey;
    this.send = send;
    this.on = on;
    this.items = JSON.parse(sessionStorage.getItem(storageKey) || "[]");
    this.inFlight = null;
    this.running = false;
    this.paused = false;
    this.wake = null;
  }

  get size() {
    return this.items.length;
  }

  pairIds() {
    return this.items.map((item) => item.pair_id);
  }

  add(item) {
    this.items.push(item);
    this.save();
    this.run();
  }

  /** Take back the newest answer if it has not started on its way; returns it or null. */
  takeBackLast() {
    const last = this.items[this.items.length - 1];
    if (!last || last === this.inFlight) return null;
    this.items.pop();
    this.save();
    return last;
  }

  /** Try again now rather than at the end of the current back-off. */
  retryNow() {
    this.paused = false;
    if (this.wake) this.wake();
    this.run();
  }

  pause() {
    this.paused = true;
  }

  save() {
    sessionStorage.setItem(this.storageKey, JSON.stringify(this.items));
    this.on.change?.();
  }

  async run() {
    if (this.running) return;
    this.running = true;
    let failures = 0;
    try {
      while (this.items.length && !this.paused) {
        const item = this.items[0];
        this.inFlight = item;
        try {
          const label = await this.send(item);
          this.items.shift();
          this.inFlight = null;
          this.save();
          if (failures) this.on.online?.();
          failures = 0;
          this.on.sent?.(item, label);
        } catch (err) {
          this.inFlight = null;
          if (err instanceof ApiError && err.status === 401) {
            this.paused = true;
            this.on.unauthorized?.(err);
          } else if (err instanceof NetworkError || (err instanceof ApiError && err.transient)) {
            this.on.offline?.(err);
            await this.backoff(BACKOFF_MS[Math.min(failures, BACKOFF_MS.length - 1)]);
            failures += 1;
          } else {
            // The service read the answer and refused it (409, 404, 422): it will refuse it
            // again, so drop it and say why.
            this.items.shift();
            this.save();
            this.on.rejected?.(item, err);
          }
        }
      }
    } finally {
      this.running = false;
      this.inFlight = null;
    }
  }

  backoff(ms) {
    return new Promise((resolve) => {
      const timer = setTimeout(done, ms);
      function done() {
        clearTimeout(timer);
        resolve();
      }
      this.wake = () => {
        this.wake = null;
        done();
      };
    });
  }
}
