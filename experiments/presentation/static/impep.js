// impep presentation page (experiments.presentation.browser).
//
// Runs the steps the session server hands out, one at a time: "calibrate" (rAF intervals),
// "text" and "rest" screens, "trial" (fixation, then the stimulus frames drawn 1:1 from
// lossless PNGs on requestAnimationFrame, sound on the AudioContext clock, keydown/keyup with
// event.timeStamp) and "end". Every result is kept in localStorage until the server has it.
// One page owns the session: the page holds api/hold open while it lives; a second page opening
// the address is answered 409 and says "already open elsewhere" (its keys are never recorded).
"use strict";

(() => {
  const base = location.pathname.endsWith("/") ? location.pathname : location.pathname + "/";
  const client = (crypto.randomUUID ? crypto.randomUUID()
                  : String(Math.random()).slice(2) + String(Date.now()));
  const textEl = document.getElementById("text");
  const statusEl = document.getElementById("status");
  const canvas = document.getElementById("stage");
  const ctx = canvas.getContext("2d", { alpha: false });
  const pendingPrefix = `impep:${base}:`;

  const state = { keys: [], focus: [], held: new Set(), waiters: [], audio: null,
                  refused: false };
  // what tests (and a curious experimenter, in the console) can look at
  window.impep = { client, phase: "idle", trial: null, shownFrame: -1, lastResult: null };

  // -- keys and focus ----------------------------------------------------------------------
  function keyCode(event) { return event.code || event.key || "unidentified"; }

  document.addEventListener("keydown", (event) => {
    const code = keyCode(event);
    if (code === "Space" || code.startsWith("Arrow")) event.preventDefault();
    state.keys.push([event.timeStamp, code, 1, event.repeat ? 1 : 0]);
    if (!event.repeat) state.held.add(code);
    for (const waiter of state.waiters.slice()) waiter(event, code);
    resumeAudio();
  }, true);
  document.addEventListener("keyup", (event) => {
    const code = keyCode(event);
    state.keys.push([event.timeStamp, code, 0, 0]);
    state.held.delete(code);
  }, true);
  function focusChange(focused) {
    state.focus.push([performance.now(), focused ? 1 : 0]);
    if (!focused) state.held.clear(); // the server releases them at this time too
  }
  window.addEventListener("blur", () => focusChange(false));
  window.addEventListener("focus", () => focusChange(true));
  document.addEventListener("visibilitychange",
                            () => focusChange(document.visibilityState === "visible"));

  function waitKey(name) {
    const wanted = name === "space" ? "Space" : `Key${name.toUpperCase()}`;
    return new Promise((resolve) => {
      const waiter = (event, code) => {
        if (code === wanted && !event.repeat) {
          state.waiters.splice(state.waiters.indexOf(waiter), 1);
          resolve(event.timeStamp);
        }
      };
      state.waiters.push(waiter);
    });
  }

  // -- audio --------------------------------------------------------------------------------
  function audioContext() {
    if (state.audio === null) {
      try {
        state.audio = new AudioContext({ latencyHint: "interactive" });
      } catch (error) {
        state.audio = { error: String(error) };
      }
    }
    return state.audio.error ? null : state.audio;
  }
  function resumeAudio() {
    const context = audioContext();
    if (context && context.state !== "running") context.resume().catch(() => {});
  }
  function audioInfo() {
    const context = audioContext();
    if (!context) return { available: false, reason: state.audio.error };
    return { available: context.state === "running", state: context.state,
             sample_rate: context.sampleRate, base_latency: context.baseLatency ?? null,
             output_latency: context.outputLatency ?? null };
  }

  // -- screens ------------------------------------------------------------------------------
  function showText(text) {
    canvas.hidden = true;
    document.body.style.background = "#000";
    textEl.hidden = false;
    textEl.textContent = text;
  }
  function setStatus(text) { statusEl.textContent = text; }
  function sizeCanvas(width, height) {
    canvas.width = width;
    canvas.height = height;
    const ratio = window.devicePixelRatio || 1; // one canvas pixel = one device pixel
    canvas.style.width = `${width / ratio}px`;
    canvas.style.height = `${height / ratio}px`;
  }
  const frame = () => new Promise((resolve) => requestAnimationFrame(resolve));
  const sleep = (ms) => new Promise((resolve) => setTimeout(resolve, ms));

  async function runCalibrate(step) {
    showText("Measuring the display...");
    sizeCanvas(step.width, step.height);
    const raf = [];
    for (let i = 0; i < step.n_frames; i += 1) raf.push(await frame());
    const ratio = window.devicePixelRatio || 1;
    return { raf_ms: raf, user_agent: navigator.userAgent, device_pixel_ratio: ratio,
             viewport_px: [Math.round(innerWidth * ratio), Math.round(innerHeight * ratio)],
             screen_px: [Math.round(screen.width * ratio), Math.round(screen.height * ratio)],
             canvas_device_px: [canvas.width, canvas.height], audio: audioInfo() };
  }

  async function runText(step) {
    showText(`${step.text}\n\nPress ${step.key.toUpperCase()} to continue.`);
    const t = await waitKey(step.key);
    return { key_ms: t, audio: audioInfo() };
  }

  async function runRest(step) {
    const end = performance.now() + 1000 * step.seconds;
    while (performance.now() < end) {
      showText(`${step.text}\n\n${Math.ceil((end - performance.now()) / 1000)} s`);
      await sleep(200);
    }
    return runText(step);
  }

  // -- frames -------------------------------------------------------------------------------
  async function loadImage(url) {
    for (let attempt = 0; ; attempt += 1) {
      try {
        const response = await fetch(url);
        if (!response.ok) throw new Error(`${response.status}`);
        return await createImageBitmap(await response.blob(),
                                       { colorSpaceConversion: "none",
                                         premultiplyAlpha: "none" });
      } catch (error) {
        if (attempt >= 20) throw error;
        await sleep(250);
      }
    }
  }

  class Frames {
    // decoded frames: all of them for a cycle, a window ahead for a long movie
    constructor(step) {
      this.step = step;
      this.images = new Map();
      this.ahead = step.cycle ? step.n_images : Math.min(step.n_images, 64);
      this.next = 0;
      this.loading = 0;
    }
    url(k) { return `${base}step/${this.step.seq}/frame/${k}.png`; }
    async preload() {
      const jobs = [];
      for (let k = 0; k < this.ahead; k += 1) jobs.push(this.load(k));
      this.next = this.ahead;
      await Promise.all(jobs);
    }
    async load(k) { this.images.set(k, await loadImage(this.url(k))); }
    image(k) { return this.images.get(k); }
    advance(current) { // keep `ahead` frames decoded past the current one (long movies)
      if (this.step.cycle) return;
      for (const [k, image] of this.images) {
        if (k < current - 1) { image.close(); this.images.delete(k); }
      }
      while (this.loading < 4 && this.next < this.step.n_images
             && this.next < current + this.ahead) {
        const k = this.next;
        this.next += 1;
        this.loading += 1;
        this.load(k).finally(() => { this.loading -= 1; });
      }
    }
    close() { for (const image of this.images.values()) image.close(); this.images.clear(); }
  }

  async function loadSound(step) {
    if (!step.audio) return null;
    const context = audioContext();
    if (!context) return { reason: `no AudioContext (${state.audio.error})` };
    const response = await fetch(`${base}step/${step.seq}/audio.wav`);
    const buffer = await context.decodeAudioData(await response.arrayBuffer());
    return { buffer };
  }

  async function runTrial(step) {
    showText("");
    window.impep.phase = "loading";
    window.impep.trial = step.trial;
    const fixation = await loadImage(`${base}step/${step.seq}/frame/fixation.png`);
    const frames = step.n_frames > 0 ? new Frames(step) : null;
    if (frames) await frames.preload();
    const sound = await loadSound(step);
    sizeCanvas(step.width, step.height);
    ctx.imageSmoothingEnabled = false;
    const grey = step.background;
    document.body.style.background = `rgb(${grey}, ${grey}, ${grey})`;
    textEl.hidden = true;
    canvas.hidden = false;

    // keys held from before the trial count from its start
    state.keys = [];
    state.focus = [];
    const start = performance.now();
    for (const code of state.held) state.keys.push([start, code, 1, 0]);

    const period = 1000 / step.refresh_hz;
    const nFixation = Math.round(step.fixation_s * step.refresh_hz);
    const raf = [];
    const shown = [];
    let late = 0;
    let audio = sound ? (sound.reason ? { reason: sound.reason } : {}) : null;
    let source = null;
    let when = null;

    // fixation
    window.impep.phase = "fixation";
    let ts = await frame();
    ctx.drawImage(fixation, 0, 0);
    const fixationOnset = ts;
    const predicted = ts + nFixation * period;
    const context = audioContext();
    if (sound && sound.buffer) {
      if (context && context.state === "running") {
        const stamp = context.getOutputTimestamp();
        when = stamp.contextTime + (predicted - stamp.performanceTime) / 1000;
        source = context.createBufferSource();
        source.buffer = sound.buffer;
        source.connect(context.destination);
        source.start(Math.max(when, context.currentTime));
        audio = { scheduled_context_time: when, late_start: when < context.currentTime };
      } else {
        audio = { reason: `the AudioContext is ${context ? context.state : "missing"} (no audio `
                          + "device, or no key pressed yet to allow sound)" };
      }
    }
    while (ts < predicted - period / 2) ts = await frame();

    // stimulus: each rAF shows the frame of its refresh; a late rAF skips what it missed
    window.impep.phase = "stimulus";
    const onset = ts;
    let drawn = -1;
    for (;;) {
      const r = Math.round((ts - onset) / period);
      raf.push(ts);
      if (r >= step.n_refreshes) {
        ctx.drawImage(fixation, 0, 0);
        break;
      }
      if (frames) {
        const k = Math.min(Math.floor(r / step.refreshes_per_frame), step.n_frames - 1);
        const index = step.cycle ? k % step.n_images : k;
        if (index !== drawn) {
          const image = frames.image(index);
          if (image) {
            ctx.drawImage(image, 0, 0);
            drawn = index;
            window.impep.shownFrame = k;
          } else {
            late += 1;
          }
        }
        shown.push(k);
        frames.advance(index);
      }
      ts = await frame();
    }
    const end = ts;
    window.impep.phase = "post";
    if (source && context) {
      const stamp = context.getOutputTimestamp();
      const audioOnset = stamp.performanceTime + (when - stamp.contextTime) * 1000;
      audio.onset_ms = audioOnset;
      audio.onset_offset_ms = audioOnset - onset;
      audio.info = audioInfo();
    }
    if (frames) frames.close();
    fixation.close();
    return { trial: step.trial, client, fixation_onset_ms: fixationOnset, onset_ms: onset,
             end_ms: end, raf_ms: raf, frames_shown: shown, late_frames: late,
             keys: state.keys.slice(), focus: state.focus.slice(), audio };
  }

  // -- talking to the server --------------------------------------------------------------
  class Refused extends Error {}

  function refused(text) {
    // another page holds the session: say so, and stop (nothing here is recorded)
    state.refused = true;
    window.impep.phase = "refused";
    canvas.hidden = true;
    showText(text);
    throw new Refused(text);
  }
  const elsewhere = "This session is already open elsewhere (in another tab or window).\n\n"
    + "Use that page: nothing done on this one is recorded.\nTo move the session here, close "
    + "the other page, then reload this one.";

  async function hold() {
    // hold the session while this page lives: the server keeps this response open
    const response = await fetch(`${base}api/hold?client=${client}`, { cache: "no-store" });
    if (response.status === 409) refused(elsewhere);
    if (!response.ok) throw new Error(`server answered ${response.status}`);
    const reader = response.body.getReader();
    (async () => {
      try {
        for (;;) { if ((await reader.read()).done) break; }
      } catch (error) { /* the connection ended */ }
      // held again after a lost connection (unless another page took the session meanwhile)
      while (!state.refused && window.impep.phase !== "end") {
        await sleep(1000);
        try { await hold(); return; } catch (error) { if (error instanceof Refused) return; }
      }
    })();
  }

  async function post(seq, result) {
    const key = pendingPrefix + seq;
    const body = JSON.stringify({ seq, result });
    try { localStorage.setItem(key, body); } catch (error) { /* storage full: post anyway */ }
    for (let attempt = 0; ; attempt += 1) {
      let response = null;
      try {
        response = await fetch(`${base}api/done?client=${client}`, {
          method: "POST", headers: { "Content-Type": "application/json" }, body });
      } catch (error) { /* connection lost: retry */ }
      if (response && response.ok) {
        localStorage.removeItem(key);
        setStatus("");
        return await response.json();
      }
      if (response && response.status === 403) { localStorage.removeItem(key); return null; }
      if (response && response.status === 409) {
        localStorage.removeItem(key); // another page holds the session and reruns this step
        refused("This session continued in another page; this one is no longer used.");
      }
      if (response && response.status === 400) {
        localStorage.removeItem(key);
        throw new Error(`the session refused this page's result (${await response.text()})`);
      }
      setStatus("connection lost: keeping the result, retrying...");
      await sleep(Math.min(5000, 250 * (attempt + 1)));
    }
  }

  async function flushPending() {
    const keys = [];
    for (let i = 0; i < localStorage.length; i += 1) {
      const key = localStorage.key(i);
      if (key && key.startsWith(pendingPrefix)) keys.push(key);
    }
    for (const key of keys) {
      const message = JSON.parse(localStorage.getItem(key));
      await post(message.seq, message.result);
    }
  }

  async function nextStep(after) {
    const response = await fetch(`${base}api/next?after=${after}&client=${client}&wait=20`,
                                 { cache: "no-store" });
    if (response.status === 204) return null;
    if (response.status === 409) {
      refused("This session continued in another page; this one is no longer used.");
    }
    if (!response.ok) throw new Error(`server answered ${response.status}`);
    return response.json();
  }

  const runners = { calibrate: runCalibrate, text: runText, rest: runRest, trial: runTrial };

  async function main() {
    for (;;) { // hold the session first (a refused page stops here and says why)
      try { await hold(); break; } catch (error) {
        if (error instanceof Refused) return;
        setStatus(`waiting for the session (${error.message})...`);
        await sleep(1000);
      }
    }
    await flushPending();
    let after = 0;
    for (;;) {
      let step;
      try {
        step = await nextStep(after);
        setStatus("");
      } catch (error) {
        if (error instanceof Refused) return;
        setStatus(`waiting for the session (${error.message})...`);
        await sleep(1000);
        continue;
      }
      if (!step) continue;
      if (step.kind === "end") {
        window.impep.phase = "end";
        showText(step.text);
        return;
      }
      window.impep.step = step.seq;
      const result = await runners[step.kind](step);
      window.impep.lastResult = result;
      await post(step.seq, result);
      window.impep.phase = "idle";
      after = step.seq;
    }
  }

  main().catch((error) => {
    if (error instanceof Refused) return;
    setStatus(`error: ${error}`);
    throw error;
  });
})();
