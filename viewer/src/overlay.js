// The page's HTML overlays: the error box and the info panel (model summary, diffrig timings and
// diagnostics from the glb's scene extras).

function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) node.setAttribute(k, v);
  for (const child of children) node.append(child);
  return node;
}

function short(value, limit = 90) {
  let text;
  if (typeof value === 'number') text = Number.isInteger(value) ? String(value) : value.toPrecision(4);
  else if (typeof value === 'string') text = value;
  else text = JSON.stringify(value);
  return text.length > limit ? `${text.slice(0, limit - 1)}…` : text;
}

// {a: {b: 1, c: [..]}, d: 2} → [["a.b", 1], ["a.c", [..]], ["d", 2]]
function flatten(obj, prefix = '', out = []) {
  for (const [k, v] of Object.entries(obj)) {
    const key = prefix ? `${prefix}.${k}` : k;
    if (v && typeof v === 'object' && !Array.isArray(v) && Object.keys(v).length) flatten(v, key, out);
    else out.push([key, v]);
  }
  return out;
}

function table(rows, { seconds = false } = {}) {
  const t = el('table');
  for (const [k, v] of rows) {
    const value = seconds && typeof v === 'number' ? `${v.toFixed(3)} s` : short(v);
    t.append(el('tr', {}, el('td', {}, k), el('td', { class: typeof v === 'number' ? 'num' : '' }, value)));
  }
  return t;
}

function section(title, data, options) {
  const body = data && typeof data === 'object' && Object.keys(data).length
    ? table(flatten(data), options)
    : el('div', { class: 'none' }, 'none');
  return [el('h3', {}, title), body];
}

export function renderInfo(box, viewer) {
  box.replaceChildren();
  const m = viewer.current;
  if (!m || !viewer.state.showInfo) return;
  box.append(el('div', { id: 'info-summary' },
    el('strong', {}, m.name),
    ` — ${m.vertexCount} vertices, ${m.bones.length} joints, ${m.clips.length} clip${m.clips.length === 1 ? '' : 's'}`));
  const extras = m.extras && typeof m.extras === 'object' ? m.extras : null;
  const diag = extras && extras.diagnostics && typeof extras.diagnostics === 'object' ? extras.diagnostics : null;
  // what the rig doubts, in full and first: a rig is judged by eye, with these in mind
  const doubts = diag && Array.isArray(diag.doubts) ? diag.doubts.map(String) : [];
  if (doubts.length) {
    box.append(el('div', { id: 'info-doubts' }, el('h3', {}, 'doubts'),
      el('ul', {}, ...doubts.map((text) => el('li', {}, text)))));
  }
  const rest = diag ? Object.fromEntries(Object.entries(diag).filter(([k]) => k !== 'doubts')) : null;
  const timings = el('div', { id: 'info-timings' }, ...section('rig timings', extras && extras.timings_s, { seconds: true }));
  const diagnostics = el('div', { id: 'info-diagnostics' }, ...section('diagnostics', rest));
  box.append(timings, diagnostics);
}

export function showErrors(box, list, errors) {
  list.replaceChildren(...errors.map((text) => el('li', {}, text)));
  box.hidden = errors.length === 0;
}
