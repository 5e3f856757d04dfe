// Two clips played as one: a single clock (the left video), one play/pause, one position,
// one speed. The right video follows; when it drifts by more than a frame it is moved back.
//
// A `Deck` is a pair of <video> elements (left, right) holding one pair's clips. The page has
// two decks stacked in the same place: the one on screen and the next pair, preloading.

export class Deck {
  constructor(left, right) {
    this.left = left;
    this.right = right;
    this.pair = null;
    for (const video of this.videos) {
      video.muted = true;
      video.playsInline = true;
      video.loop = true;
      video.preload = "auto";
    }
  }

  get videos() {
    return [this.left, this.right];
  }

  /** Start fetching a pair's clips (the server signs the URLs; Range requests work). */
  load(pair) {
    this.pair = pair;
    this.left.src = pair.left.url;
    this.right.src = pair.right.url;
    for (const video of this.videos) video.load();
  }

  clear() {
    this.pair = null;
    for (const video of this.videos) {
      video.pause();
      video.removeAttribute("src");
      video.load();
    }
  }

  /** Both clips can play from the current position without waiting. */
  get ready() {
    return this.videos.every((v) => v.readyState >= HTMLMediaElement.HAVE_FUTURE_DATA);
  }

  whenReady() {
    if (this.ready) return Promise.resolve();
    return new Promise((resolve) => {
      const check = () => {
        if (!this.ready) return;
        for (const v of this.videos) v.removeEventListener("canplay", check);
        resolve();
      };
      for (const v of this.videos) v.addEventListener("canplay", check);
    });
  }
}

export class PairPlayer {
  /** @param {(state) => void} onTick  called once per animation frame with the position */
  constructor(decks, onTick) {
    this.decks = decks;
    this.active = null;
    this.playing = true; // what the person asked for; survives pair changes
    this.rate = 1;
    this.onTick = onTick;
    this.loop = this.loop.bind(this);
    requestAnimationFrame(this.loop);
  }

  get fps() {
    return this.active?.pair?.left.fps || 20;
  }

  get frameCount() {
    const pair = this.active?.pair;
    return pair ? Math.min(pair.left.frame_count, pair.right.frame_count) : 1;
  }

  /** The frame on screen (0-based) from the clock's time. */
  get frame() {
    if (!this.active) return 0;
    const t = this.active.left.currentTime;
    return Math.min(this.frameCount - 1, Math.max(0, Math.floor(t * this.fps + 1e-3)));
  }

  /** Put a deck on screen, from its first frame, playing if the person had it playing.
   *  Returns a promise of the first 'playing' event of both clips (or null when paused). */
  show(deck) {
    const previous = this.active;
    this.active = deck;
    for (const d of this.decks) {
      const on = d === deck;
      for (const v of d.videos) v.classList.toggle("on-stage", on);
    }
    if (previous && previous !== deck) for (const v of previous.videos) v.pause();
    for (const v of deck.videos) {
      v.playbackRate = this.rate;
      if (v.currentTime !== 0) v.currentTime = 0;
    }
    return this.playing ? this.start() : null;
  }

  start() {
    const deck = this.active;
    const started = deck.videos.map(
      (v) =>
        new Promise((resolve) => {
          if (!v.paused && v.readyState >= HTMLMediaElement.HAVE_FUTURE_DATA) {
            resolve(performance.now());
            return;
          }
          v.addEventListener("playing", () => resolve(performance.now()), { once: true });
        }),
    );
    for (const v of deck.videos) v.play().catch(() => {});
    return Promise.all(started).then((times) => Math.max(...times));
  }

  toggle() {
    this.playing = !this.playing;
    if (!this.active) return;
    if (this.playing) this.start();
    else this.pauseBoth();
  }

  pauseBoth() {
    for (const v of this.active.videos) v.pause();
    this.alignRight();
  }

  /** Show frame `index` (0-based) in both clips: the middle of the frame, so rounding in the
   *  decoder cannot land on a neighbour. */
  seekFrame(index) {
    if (!this.active) return;
    const i = Math.min(this.frameCount - 1, Math.max(0, index));
    const t = (i + 0.5) / this.fps;
    for (const v of this.active.videos) v.currentTime = t;
  }

  step(delta) {
    if (!this.active) return;
    this.playing = false;
    this.pauseBoth();
    this.seekFrame(this.frame + delta);
  }

  setRate(rate) {
    this.rate = rate;
    if (!this.active) return;
    for (const v of this.active.videos) v.playbackRate = rate;
  }

  alignRight() {
    const { left, right } = this.active;
    if (Math.abs(right.currentTime - left.currentTime) > 1e-3) right.currentTime = left.currentTime;
  }

  loop() {
    requestAnimationFrame(this.loop);
    const deck = this.active;
    if (!deck?.pair) return;
    const { left, right } = deck;
    if (this.playing && !left.seeking && !right.seeking) {
      // Past a frame apart (a stall, a loop restart): move the follower onto the clock.
      if (Math.abs(right.currentTime - left.currentTime) > 1 / this.fps) {
        right.currentTime = left.currentTime;
      }
      if (right.paused && !left.paused) right.play().catch(() => {});
    }
    this.onTick({ frame: this.frame, frameCount: this.frameCount, playing: this.playing });
  }
}
