// window.diffrigViewer: a small read-mostly API for tests and scripts, so they can check the viewer's
// state without guessing from pixels. Setters go through the panel's controllers (the same code path
// as a click).

import * as THREE from 'three';

function vec(v) {
  return [v.x, v.y, v.z];
}

export function installHook(viewer, controllers, ready, app = null) {
  const worldOf = (bone) => {
    bone.updateWorldMatrix(true, false);
    return new THREE.Vector3().setFromMatrixPosition(bone.matrixWorld);
  };
  const hook = {
    ready, // a Promise: resolves once the models named in the URL have loaded or failed
    isReady: false,
    errors: viewer.errors, // load errors, as shown in the error box (live array)
    get frames() { return viewer.frames; },
    get models() { return viewer.models.map((m) => m.name); },
    get current() { return viewer.current ? viewer.current.name : null; },
    get clipNames() { return viewer.current ? viewer.current.clips.map((c) => c.name) : []; },
    get clip() { return viewer.state.clip; },
    get duration() { return viewer.duration; },
    get time() { return viewer.time; },
    get playing() { return viewer.state.playing; },
    get boneNames() { return viewer.current ? viewer.current.boneNames : []; },
    get jointNames() { return viewer.current ? viewer.current.skinJointNames : []; },
    get rootBone() { return viewer.current && viewer.current.rootBone ? viewer.current.rootBone.name : null; },
    get extras() { return viewer.current ? viewer.current.extras : null; },
    // The local app (diffrig serve): {enabled, busy, config, options, jobs: [{id, kind, file, status,
    // stage, step, steps, stagesSeen, error, models, clips, targets, seconds, finished}], clipLog:
    // [the panel's clip log lines], modelIds: {name: id}}.
    get app() { return app ? app.state() : { enabled: false, busy: false, jobs: [], clipLog: [], modelIds: {} }; },
    get serverId() { return viewer.current && viewer.current.serverId ? viewer.current.serverId : null; },
    state() { return { ...viewer.state }; },
    // Toggles and sliders by state key: showMesh, showSkeleton, floorHeight, lockHips, speed, time,
    // heatmap, heatJoint, clip, model, showInfo (and in the local app clipTarget, fixOrientation).
    set(key, value) {
      const ctrl = controllers[key];
      if (!ctrl) throw new Error(`no control ${key}`);
      ctrl.setValue(value);
      return viewer.nextFrame();
    },
    setPlaying(on) {
      if (viewer.state.playing !== on) viewer.setPlaying(on);
      return viewer.nextFrame();
    },
    seek(t) { return hook.set('time', t); },
    selectModel(name) { return hook.set('model', name); },
    loadURL(url) { return viewer.loadURL(url, { select: true }).then((m) => (m ? m.name : null)); },
    nextFrame() { return viewer.nextFrame(); },
    // Point the camera at the shown model in its current pose (the panel's "frame camera").
    frame() {
      if (viewer.current) viewer.frame(viewer.current.computeBox());
      return viewer.nextFrame();
    },
    // World positions {bone name: [x, y, z]} and world matrices {name: [16 numbers, column-major]}.
    bonePositions() {
      const out = {};
      for (const b of viewer.current ? viewer.current.bones : []) out[b.name] = vec(worldOf(b));
      return out;
    },
    boneMatrices() {
      const out = {};
      for (const b of viewer.current ? viewer.current.bones : []) {
        b.updateWorldMatrix(true, false);
        out[b.name] = b.matrixWorld.toArray();
      }
      return out;
    },
    rootPosition() {
      const b = viewer.current && viewer.current.rootBone;
      return b ? vec(worldOf(b)) : null;
    },
    floorY() { return viewer.floor.getWorldPosition(new THREE.Vector3()).y; },
    meshVisible() { return viewer.current ? viewer.current.meshes.some((m) => m.visible) : false; },
    skeletonVisible() { return viewer.current ? viewer.current.helper.visible && viewer.current.helper.parent !== null : false; },
    heatmap() {
      const m = viewer.current;
      return {
        enabled: viewer.heat !== null,
        joint: viewer.heat ? viewer.heat.bone : null,
        maxWeight: viewer.heat ? viewer.heat.maxWeight : 0,
        influenced: viewer.heat ? viewer.heat.influenced : 0,
        materials: m ? m.skinned.map((s) => s.material.type) : [],
      };
    },
    screenBox() { return viewer.screenBox(); },
  };
  window.diffrigViewer = hook;
  ready.then(() => { hook.isReady = true; });
  return hook;
}
