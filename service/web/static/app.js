// WorldDrive page: plain JavaScript, no build step. Talks to the public API (/plan, /simulate) and the
// page helpers under /web/ (scenes, pictures). An API key, when typed in, is sent as a Bearer token.
"use strict";

const state = { frames: [], scene: null, plan: null, jobTimer: null, videoUrl: null };
const $ = (id) => document.getElementById(id);
const SUB_SCORES = ["nc", "dac", "ttc", "comfort", "ep"];

function authHeaders(extra = {}) {
  const key = $("api-key").value.trim();
  return key ? { ...extra, Authorization: `Bearer ${key}` } : extra;
}

async function errorText(response) {
  try {
    const body = await response.json();
    if (body && body.error) {
      const field = body.error.field ? `${body.error.field}: ` : "";
      return `${response.status} ${body.error.code}: ${field}${body.error.reason}`;
    }
  } catch (_) { /* not JSON */ }
  return `${response.status} ${response.statusText}`;
}

async function api(path, options = {}, retries = 0) {
  for (let attempt = 0; ; attempt++) {
    const response = await fetch(path, { ...options, headers: authHeaders(options.headers || {}) });
    if (response.status === 503 && attempt < retries) {
      const wait = Number(response.headers.get("Retry-After") || 1);
      await new Promise((resolve) => setTimeout(resolve, 1000 * Math.min(wait, 5)));
      continue;
    }
    if (!response.ok) throw new Error(await errorText(response));
    return response;
  }
}

function setStatus(id, text, isError = false) {
  const element = $(id);
  element.textContent = text;
  element.classList.toggle("error", isError);
}

function showFrames(blobs) {
  const strip = $("frame-strip");
  strip.replaceChildren(...blobs.map((blob, i) => {
    const image = document.createElement("img");
    image.src = URL.createObjectURL(blob);
    image.alt = `frame ${i} (t = ${(-1.5 + 0.5 * i).toFixed(1)} s)`;
    image.title = image.alt;
    return image;
  }));
}

async function loadScenes() {
  const response = await api("/web/scenes");
  const { scenes } = await response.json();
  $("scene-select").replaceChildren(...scenes.map((scene) => new Option(scene.id, scene.id)));
  if (scenes.length) await loadScene(scenes[0].id);
}

async function loadScene(sceneId) {
  setStatus("plan-status", `loading scene ${sceneId} ...`);
  const scene = await (await api(`/web/scenes/${encodeURIComponent(sceneId)}`)).json();
  const frames = await Promise.all(scene.frames.map(async (url) => (await api(url)).blob()));
  state.frames = frames;
  state.scene = scene.id;
  document.querySelector("input[name=source][value=scene]").checked = true;
  [$("vx").value, $("vy").value] = scene.ego_status.velocity;
  [$("ax").value, $("ay").value] = scene.ego_status.acceleration;
  $("command").value = scene.ego_status.driving_command;
  showFrames(frames);
  setStatus("plan-status", `scene ${scene.id} (${scene.kind}) loaded: press Plan`);
}

function useUploads(fileList) {
  const files = Array.from(fileList).sort((a, b) => a.name.localeCompare(b.name));
  if (files.length !== 4) {
    setStatus("plan-status", `choose exactly 4 frames (oldest first by file name), got ${files.length}`, true);
    return;
  }
  state.frames = files;
  state.scene = null;
  document.querySelector("input[name=source][value=upload]").checked = true;
  showFrames(files);
  setStatus("plan-status", "4 uploaded frames: set the ego status and press Plan");
}

function egoStatus() {
  const number = (id) => Number($(id).value);
  return {
    velocity: [number("vx"), number("vy")],
    acceleration: [number("ax"), number("ay")],
    driving_command: $("command").value,
  };
}

function framesForm() {
  const form = new FormData();
  state.frames.forEach((blob, i) => form.append("frames", blob, blob.name || `frame${i}.png`));
  return form;
}

function blobToDataUrl(blob) {
  return new Promise((resolve, reject) => {
    const reader = new FileReader();
    reader.onload = () => resolve(reader.result);
    reader.onerror = () => reject(reader.error);
    reader.readAsDataURL(blob);
  });
}

function colour(value) { // same scale as the pictures: red 0 -> yellow -> green 1
  const score = Math.min(1, Math.max(0, value));
  const rgb = score < 0.5 ? [230, Math.round(60 + 340 * score), 40] : [Math.round(230 - 400 * (score - 0.5)), 200, 40];
  return `rgb(${rgb.join(",")})`;
}

async function plan() {
  if (state.frames.length !== 4) { setStatus("plan-status", "load a scene or upload 4 frames first", true); return; }
  $("plan-button").disabled = true;
  setStatus("plan-status", "planning ...");
  try {
    const form = framesForm();
    form.append("ego_status", JSON.stringify(egoStatus()));
    form.append("k", $("k").value);
    const result = await (await api("/plan", { method: "POST", body: form }, 3)).json();
    state.plan = result;
    await showPlan(result);
    setStatus("plan-status", `planned: ${result.candidates.length} candidates, #${result.selected} selected`);
  } catch (error) {
    setStatus("plan-status", `plan failed: ${error.message}`, true);
  } finally {
    $("plan-button").disabled = false;
  }
}

async function showPlan(result) {
  const rewards = result.candidates.map((c) => c.reward);
  const low = Math.min(...rewards), span = Math.max(...rewards) - low;
  const body = {
    scene: state.scene,
    candidates: result.candidates.map((c) => c.poses),
    rewards,
    selected: result.selected,
  };
  const rows = result.candidates.map((candidate, i) => {
    const row = document.createElement("tr");
    row.className = i === result.selected ? "selected" : "";
    const swatch = `<span class="swatch" style="background:${colour(span > 1e-9 ? (candidate.reward - low) / span : 1)}"></span>`;
    row.innerHTML = `<td>${swatch}${i}</td><td>${candidate.reward.toFixed(3)}</td><td>${candidate.planner_score.toFixed(3)}</td>`
      + SUB_SCORES.map((name) => `<td>${candidate.scores[name].toFixed(2)}</td>`).join("")
      + `<td><button type="button" class="simulate-button" data-index="${i}">Simulate</button></td>`;
    return row;
  });
  $("candidates").tBodies[0].replaceChildren(...rows);
  const timing = result.timing_ms;
  $("plan-timing").textContent = `server ${timing.server_total.toFixed(0)} ms (model ${timing.model.toFixed(0)} ms, batch of ${result.batch_size}); model ${result.model.preset}, checkpoint ${result.model.checkpoint || "none (random init)"}`;
  $("plan-panel").hidden = false;
  $("simulate-panel").hidden = false;
  const cameraBody = state.scene ? body : { ...body, frame: await blobToDataUrl(state.frames[3]) };
  const [camera, bev] = await Promise.all([
    api("/web/render/camera.png", { method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify(cameraBody) }),
    api("/web/render/bev.png", { method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify(body) }),
  ]);
  $("camera-image").src = URL.createObjectURL(await camera.blob());
  $("bev-image").src = URL.createObjectURL(await bev.blob());
}

async function simulate(index) {
  const candidate = state.plan.candidates[index];
  clearTimeout(state.jobTimer);
  $("video").hidden = true;
  $("sim-progress").value = 0;
  setStatus("sim-status", `submitting candidate #${index} ...`);
  try {
    const form = framesForm();
    form.append("trajectory", JSON.stringify(candidate.poses));
    if ($("steps").value) form.append("steps", $("steps").value);
    const job = await (await api("/simulate", { method: "POST", body: form })).json();
    followJob(job.id, index);
  } catch (error) {
    setStatus("sim-status", `simulate failed: ${error.message}`, true);
  }
}

async function followJob(jobId, index) {
  let job;
  try {
    job = await (await api(`/simulate/${jobId}`)).json();
  } catch (error) {
    setStatus("sim-status", `job ${jobId}: ${error.message}; retrying`, true);
    state.jobTimer = setTimeout(() => followJob(jobId, index), 1000);
    return;
  }
  $("sim-progress").value = job.progress.fraction;
  if (job.status === "queued") {
    setStatus("sim-status", `candidate #${index}: queued (${job.queue_position ?? "?"} jobs ahead)`);
  } else if (job.status === "running") {
    setStatus("sim-status", `candidate #${index}: denoising step ${job.progress.step} of ${job.progress.total}`);
  } else if (job.status === "succeeded") {
    const video = await (await api(job.urls.video)).blob();
    if (state.videoUrl) URL.revokeObjectURL(state.videoUrl);
    state.videoUrl = URL.createObjectURL(video);
    const player = $("video");
    player.src = state.videoUrl;
    player.hidden = false;
    player.play().catch(() => { /* autoplay refused: the controls remain */ });
    setStatus("sim-status", `candidate #${index}: simulated future, ${job.video.frames} frames over ${job.video.duration_s} s (job ${job.id})`);
    return;
  } else {
    const reason = job.error ? `${job.error.code}: ${job.error.message}` : job.status;
    setStatus("sim-status", `candidate #${index}: ${job.status} (${reason})`, true);
    return;
  }
  state.jobTimer = setTimeout(() => followJob(jobId, index), 500);
}

document.addEventListener("DOMContentLoaded", () => {
  $("api-key").value = localStorage.getItem("worlddrive-api-key") || "";
  $("api-key").addEventListener("change", () => localStorage.setItem("worlddrive-api-key", $("api-key").value.trim()));
  $("scene-select").addEventListener("change", (event) => loadScene(event.target.value).catch((error) => setStatus("plan-status", error.message, true)));
  $("frame-files").addEventListener("change", (event) => useUploads(event.target.files));
  $("plan-button").addEventListener("click", plan);
  $("candidates").addEventListener("click", (event) => {
    const button = event.target.closest(".simulate-button");
    if (button) simulate(Number(button.dataset.index));
  });
  loadScenes().catch((error) => setStatus("plan-status", `could not load scenes: ${error.message}`, true));
});
