// The local app (`diffrig serve`): upload a mesh to rig and skin it, upload BVH clips to retarget them
// onto the rigged models. Enabled only when the server says so (GET api/config → {"app": true}); on
// `diffrig view` or a static server the page stays a plain viewer.
//
// Every upload becomes a server job; the page polls it (api/jobs/<id>), shows its stage in the job
// box, and on success loads the new model (or reloads the models that got a clip and plays it).
// Failures (refused uploads, failed jobs, a lost server) go to the viewer's error box.
//
// A clip sent while the newest mesh is still being rigged is for that mesh's model: it is sent as
// model=job:<rig job>, and the server retargets it once the model is ready (its jobs run in order).
// The page shows results in the order the jobs were started, and lists each clip with the model(s)
// it went to in the panel's clip log.

const POLL_MS = 250;
const MESH_TYPES = ['.obj', '.ply', '.off', '.stl', '.glb'];
const CLIP_TYPES = ['.bvh'];
const SHOWN = 'shown model';
const ALL = 'all models';

function extension(name) {
  const m = /\.[^./\\]+$/.exec(name);
  return m ? m[0].toLowerCase() : '';
}

function megabytes(n) {
  return `${(n / (1 << 20)).toPrecision(3).replace(/\.?0+$/, '')} MB`;
}

const sleep = (ms) => new Promise((resolve) => setTimeout(resolve, ms));

export class LocalApp {
  constructor(viewer, { jobBox, jobList, meshInput, clipInput }) {
    this.viewer = viewer;
    this.enabled = false;
    this.config = null;
    this.jobs = []; // the page's view of each job it started (see record())
    this.options = { clipTarget: SHOWN, fixOrientation: false };
    this.jobBox = jobBox;
    this.jobList = jobList;
    this.meshInput = meshInput;
    this.clipInput = clipInput;
    this.clipLog = null; // the panel's list of clips and their models (built with the panel)
    this.newestMesh = null; // {file, job: Promise of the upload's job (null: refused), pending}
    this.turn = Promise.resolve(); // resolves once the last followed job's result is shown
    meshInput.addEventListener('change', () => {
      const files = [...meshInput.files];
      meshInput.value = '';
      for (const file of files) this.uploadMesh(file);
    });
    clipInput.addEventListener('change', () => {
      const files = [...clipInput.files];
      clipInput.value = '';
      this.uploadClips(files);
    });
  }

  // Ask the server whether it is the local app. Never throws.
  async detect() {
    try {
      const response = await fetch('api/config', { cache: 'no-store' });
      const config = response.ok ? await response.json() : null;
      this.enabled = Boolean(config && config.app);
      this.config = this.enabled ? config : null;
    } catch {
      this.enabled = false;
    }
    return this.enabled;
  }

  // The panel's folder (built once the server said it is the app); its controllers join `controllers`.
  buildGui(gui, controllers) {
    const folder = gui.addFolder('Rig & animate');
    const actions = {
      rigMesh: () => this.meshInput.click(),
      addClip: () => this.clipInput.click(),
    };
    folder.add(actions, 'rigMesh').name('rig a mesh…');
    controllers.fixOrientation = folder.add(this.options, 'fixOrientation').name('fix orientation');
    folder.add(actions, 'addClip').name('add BVH clip…');
    controllers.clipTarget = folder.add(this.options, 'clipTarget', [SHOWN, ALL]).name('clips onto');
    this.clipLog = document.createElement('ul');
    this.clipLog.id = 'clip-log';
    this.clipLog.hidden = true;
    folder.$children.append(this.clipLog);
    // First in the panel: here it is what the page is for.
    gui.$children.insertBefore(folder.domElement, gui.$children.firstChild);
    return folder;
  }

  // The models the server has already rigged (a reused work folder, another tab's uploads).
  async loadServerModels() {
    let list = [];
    try {
      const response = await fetch('api/models', { cache: 'no-store' });
      list = (await response.json()).models || [];
    } catch (err) {
      this.viewer.reportError(`model list: ${err.message || err}`);
      return;
    }
    for (const entry of list) if (entry.id) await this.showServerModel(entry, { select: false });
  }

  modelOf(id) {
    return this.viewer.models.find((m) => m.serverId === id) || null;
  }

  async showServerModel(entry, { select = true } = {}) {
    const model = await this.viewer.loadURL(entry.url, { select, name: entry.name });
    if (model) {
      model.serverId = entry.id;
      model.serverVersion = entry.version;
    }
    return model;
  }

  // -- uploads ------------------------------------------------------------------------------------------

  // A client-side check first (type, size), so an oversized file is not sent at all.
  refusal(file, types) {
    const ext = extension(file.name);
    if (!types.includes(ext)) {
      return `${file.name}: unsupported file type (${ext ? `'${ext}'` : 'no extension'}; expected ${types.join(', ')})`;
    }
    const limit = this.config.max_upload_bytes;
    if (file.size > limit) {
      return `${file.name}: ${megabytes(file.size)} is over the upload limit of ${megabytes(limit)} (diffrig serve --max-upload-mb)`;
    }
    if (file.size === 0) return `${file.name}: file is empty`;
    return null;
  }

  async post(endpoint, file, params) {
    const query = new URLSearchParams({ name: file.name, ...params });
    let response;
    try {
      response = await fetch(`${endpoint}?${query}`, {
        method: 'POST',
        body: file,
        headers: { 'Content-Type': 'application/octet-stream' },
      });
    } catch (err) {
      this.viewer.reportError(`${file.name}: upload failed (${err.message || err})`);
      return null;
    }
    let body = null;
    try {
      body = await response.json();
    } catch {
      body = null;
    }
    if (!response.ok || !body || !body.job) {
      this.viewer.reportError(body && body.error ? body.error : `${file.name}: upload refused (HTTP ${response.status})`);
      return null;
    }
    return body.job;
  }

  async uploadMesh(file) {
    if (!this.enabled) return null;
    const problem = this.refusal(file, (this.config.mesh_types || MESH_TYPES));
    if (problem) {
      this.viewer.reportError(problem);
      return null;
    }
    const params = this.options.fixOrientation ? { fix_orientation: '1' } : {};
    const upload = { file: file.name, job: this.post('api/upload/mesh', file, params), pending: true };
    this.newestMesh = upload;
    try {
      const job = await upload.job;
      return job ? await this.follow(job) : null;
    } finally {
      upload.pending = false; // shown, failed or refused: clips go onto the shown model again
    }
  }

  async uploadClips(files) {
    for (const file of files) await this.uploadClip(file);
  }

  async uploadClip(file) {
    if (!this.enabled) return null;
    const problem = this.refusal(file, (this.config.clip_types || CLIP_TYPES));
    if (problem) {
      this.viewer.reportError(problem);
      return null;
    }
    let model = 'all';
    if (this.options.clipTarget === SHOWN) {
      model = await this.shownTarget(file);
      if (!model) return null;
    }
    const job = await this.post('api/upload/bvh', file, { model });
    return job ? this.follow(job) : null;
  }

  // What "the shown model" means for a clip: the model of a mesh uploaded and not shown yet (the one
  // the user is waiting for: job:<its rig job>), else the model on screen. Null (reported) if none.
  async shownTarget(file) {
    const newest = this.newestMesh;
    if (newest && newest.pending) {
      const job = await newest.job;
      if (job) return `job:${job.id}`;
      this.viewer.reportError(`${file.name}: not added: the upload of ${newest.file} failed`);
      return null;
    }
    const shown = this.viewer.current;
    if (!shown || !shown.serverId) {
      this.viewer.reportError(`${file.name}: the shown model was not rigged by this server `
        + "(rig a mesh first, or set 'clips onto' to all models)");
      return null;
    }
    return shown.serverId;
  }

  // -- jobs ---------------------------------------------------------------------------------------------

  record(job) {
    let rec = this.jobs.find((j) => j.id === job.id);
    if (!rec) {
      rec = { id: job.id, kind: job.kind, file: job.file, stagesSeen: [] };
      this.jobs.push(rec);
    }
    Object.assign(rec, {
      status: job.status, stage: job.stage, step: job.step, steps: job.steps, error: job.error,
      models: job.models, clips: job.clips, targets: job.targets || [], seconds: job.seconds,
    });
    if (job.status === 'running' && !rec.stagesSeen.includes(job.stage)) rec.stagesSeen.push(job.stage);
    this.renderJobs();
    return rec;
  }

  // Poll the job until it ends, then show what it made, after the jobs started before it have shown
  // theirs (a clip for a model being rigged is applied once that model is on the page). Resolves with
  // the page's record of the job.
  async follow(job) {
    const previous = this.turn;
    let myTurnDone;
    this.turn = new Promise((resolve) => { myTurnDone = resolve; });
    try {
      return await this.poll(job, previous);
    } finally {
      myTurnDone();
    }
  }

  async poll(job, previous) {
    let rec = this.record(job);
    let failures = 0;
    while (rec.status === 'queued' || rec.status === 'running') {
      await sleep(POLL_MS);
      try {
        const response = await fetch(`api/jobs/${job.id}`, { cache: 'no-store' });
        if (!response.ok) throw new Error(`HTTP ${response.status}`);
        rec = this.record(await response.json());
        failures = 0;
      } catch (err) {
        failures += 1;
        if (failures >= 8) {
          rec.status = 'error';
          rec.error = `${rec.file}: lost contact with the server (${err.message || err})`;
        }
      }
    }
    await previous;
    if (rec.status === 'error') {
      this.viewer.reportError(rec.error || `${rec.file}: failed`);
    } else if (rec.kind === 'rig') {
      for (const entry of rec.models) await this.showServerModel(entry, { select: true });
    } else {
      await this.applyClips(rec);
    }
    rec.finished = true;
    this.renderJobs();
    setTimeout(() => this.renderJobs(), 2500);
    return rec;
  }

  // Reload the models that got the clip (or load them, if this page did not have them) and play it.
  async applyClips(rec) {
    const clip = rec.clips[0] || '';
    const shownId = this.viewer.current ? this.viewer.current.serverId : null;
    for (const entry of rec.models) {
      const old = this.modelOf(entry.id);
      const model = old ? await this.viewer.reloadModel(old, entry.url) : await this.showServerModel(entry, { select: false });
      if (!model) continue;
      model.serverId = entry.id;
      model.serverVersion = entry.version;
    }
    const shown = this.viewer.current;
    if (shown && shown.serverId && rec.models.some((e) => e.id === shown.serverId) && clip) {
      this.viewer.playClip(clip);
      if (!this.viewer.state.playing) this.viewer.setPlaying(true);
    } else if (!shownId && rec.models[0]) {
      const first = this.modelOf(rec.models[0].id);
      if (first) this.viewer.selectModel(first.name);
    }
  }

  get busy() {
    return this.jobs.some((j) => !j.finished);
  }

  // The rig job (started from this page) that a clip job waits for, if it has not ended yet.
  awaitedRig(rec) {
    for (const target of rec.targets || []) {
      const rig = target.after && this.jobs.find((j) => j.id === target.after);
      if (rig && (rig.status === 'queued' || rig.status === 'running')) return rig;
    }
    return null;
  }

  // One line per clip job: the clip, the model(s) it is for or went to, and how far it got.
  clipLogLines() {
    const lines = [];
    for (const rec of this.jobs) {
      if (rec.kind !== 'clip') continue;
      const names = (rec.targets || []).map((t) => t.name).join(', ') || '?';
      let text;
      if (rec.status === 'done') {
        text = `${rec.clips.join(', ') || rec.file} → ${rec.models.map((m) => m.name).join(', ')}`;
      } else if (rec.status === 'error') {
        text = `${rec.file} → ${names}: not added`;
      } else {
        const rig = this.awaitedRig(rec);
        text = `${rec.file} → ${names}: ${rig ? `waiting for ${rig.file}` : rec.status === 'queued' ? 'queued' : 'retargeting'}`;
      }
      lines.push([text, rec.status]);
    }
    return lines;
  }

  renderClipLog() {
    if (!this.clipLog) return;
    const lines = this.clipLogLines();
    this.clipLog.replaceChildren(...lines.map(([text, status]) => {
      const li = document.createElement('li');
      li.className = `clip-${status}`;
      li.textContent = text;
      return li;
    }));
    this.clipLog.hidden = lines.length === 0;
  }

  // The job box: one line per job that is running, queued or just ended.
  renderJobs() {
    this.renderClipLog();
    const now = performance.now();
    const lines = [];
    for (const rec of this.jobs) {
      if (rec.finished) {
        rec.endedAt = rec.endedAt || now;
        if (now - rec.endedAt > 2400 || rec.status === 'error') continue;
      }
      const verb = rec.kind === 'rig' ? 'rigging' : 'retargeting';
      const onto = rec.kind === 'clip' && rec.targets && rec.targets.length
        ? ` onto ${rec.targets.map((t) => t.name).join(', ')}` : '';
      let text;
      if (rec.status === 'queued') {
        const rig = rec.kind === 'clip' ? this.awaitedRig(rec) : null;
        text = `${verb} ${rec.file}${onto}: ${rig ? `waiting for ${rig.file}` : 'queued'}`;
      } else if (rec.status === 'running') text = `${verb} ${rec.file}: ${rec.stage} (${rec.step}/${rec.steps.length})`;
      else if (rec.status === 'done') {
        const secs = rec.seconds != null ? ` in ${rec.seconds.toFixed(1)} s` : '';
        const models = rec.kind === 'clip' && rec.models.length ? ` to ${rec.models.map((m) => m.name).join(', ')}` : '';
        text = rec.kind === 'rig' ? `${rec.file} rigged${secs}` : `${rec.clips.join(', ') || rec.file} added${models}${secs}`;
      } else continue;
      const fraction = rec.status === 'done' ? 1 : rec.steps && rec.steps.length ? Math.max(0, rec.step - 0.5) / rec.steps.length : 0;
      lines.push([text, fraction, rec.status]);
    }
    this.jobList.replaceChildren(...lines.map(([text, fraction, status]) => {
      const li = document.createElement('li');
      li.className = `job-${status}`;
      const label = document.createElement('span');
      label.textContent = text;
      const bar = document.createElement('progress');
      bar.max = 1;
      bar.value = fraction;
      li.append(label, bar);
      return li;
    }));
    this.jobBox.hidden = lines.length === 0;
  }

  // For the test hook: plain copies.
  state() {
    return {
      enabled: this.enabled,
      busy: this.busy,
      config: this.config,
      options: { ...this.options },
      jobs: this.jobs.map((j) => ({ ...j, stagesSeen: [...j.stagesSeen] })),
      clipLog: this.clipLogLines().map(([text]) => text),
      modelIds: Object.fromEntries(this.viewer.models.filter((m) => m.serverId).map((m) => [m.name, m.serverId])),
    };
  }
}

export { MESH_TYPES, CLIP_TYPES, extension };
