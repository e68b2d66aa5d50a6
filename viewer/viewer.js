// bimloc viewer: floor plans, keyframes and localized photos of a project.
// Hand-written, no framework, no network beyond this service's own JSON API.
//
// World frame: IFC coordinates, metres, Z up; the plan is world XY seen from above (+Y up on
// the screen). Poses are world_from_camera with OpenCV camera axes (+x right, +y down,
// +z forward), so a camera's heading on the plan is the XY part of R(q)'s third column.
'use strict';

(() => {
  const SVG_NS = 'http://www.w3.org/2000/svg';
  const TOKEN_KEY = 'bimloc.token';
  const MAX_MATCH_LINES = 250;

  const $ = (id) => document.getElementById(id);

  const state = {
    projects: [],
    project: null, // the Project JSON
    spaces: [],
    keyframes: [],
    localizations: [], // newest first
    storeys: [], // {name, elevation, zMin, zMax, spaces: []}
    storey: null, // name
    view: null, // {cx, cy, scale} (world centre, pixels per metre)
    selectedLoc: null, // id
    selectedKf: null, // id
    freshLoc: null, // id of the one just localized
    prior: null, // {x, y, z, heading} from the plan
    picking: false,
    userMoved: false,
    swallowClick: false,
    detailToken: 0,
  };

  // ---------------------------------------------------------------- API with bearer tokens

  let tokenPrompt = null;

  function token() {
    return sessionStorage.getItem(TOKEN_KEY);
  }

  function showAuthState() {
    const has = !!token();
    $('sign-out').hidden = !has;
    $('auth-state').textContent = has ? 'Signed in with a token' : '';
  }

  // Asks for a token (one dialog for however many requests wait on it).
  function askToken(message) {
    if (tokenPrompt) return tokenPrompt;
    tokenPrompt = new Promise((resolve) => {
      const dialog = $('token-dialog');
      const form = $('token-form');
      const input = $('token-input');
      $('token-error').textContent = message || '';
      input.value = '';
      const onSubmit = (event) => {
        event.preventDefault();
        const value = input.value.trim();
        if (!value) {
          $('token-error').textContent = 'Enter a token.';
          return;
        }
        sessionStorage.setItem(TOKEN_KEY, value);
        form.removeEventListener('submit', onSubmit);
        dialog.close();
        tokenPrompt = null;
        showAuthState();
        resolve(value);
      };
      form.addEventListener('submit', onSubmit);
      dialog.addEventListener('cancel', (e) => e.preventDefault(), { once: true });
      dialog.showModal();
      input.focus();
    });
    return tokenPrompt;
  }

  class ApiError extends Error {
    constructor(status, code, message, retryAfter) {
      super(message);
      this.status = status;
      this.code = code;
      this.retryAfter = retryAfter;
    }
  }

  // fetch() against the API: adds the token, asks for one on 401 and retries.
  async function request(path, options = {}) {
    let rejected = false;
    for (;;) {
      const headers = new Headers(options.headers || {});
      const t = token();
      if (t) headers.set('Authorization', `Bearer ${t}`);
      const res = await fetch(path, { ...options, headers });
      if (res.status !== 401) return res;
      if (t) sessionStorage.removeItem(TOKEN_KEY);
      showAuthState();
      await askToken(rejected || t ? 'That token was not accepted. Try another one.' : '');
      rejected = true;
    }
  }

  async function failure(res) {
    let code = 'http_' + res.status;
    let message = `${res.status} ${res.statusText}`;
    try {
      const body = await res.json();
      if (body && body.error) {
        code = body.error.code;
        message = body.error.message;
      }
    } catch (_) {
      /* not JSON */
    }
    return new ApiError(res.status, code, message, res.headers.get('Retry-After'));
  }

  async function getJson(path) {
    const res = await request(path);
    if (!res.ok) throw await failure(res);
    return res.json();
  }

  // Every page of a paged listing (`limit` within what the listing allows).
  async function getAll(path, key, limit, maxItems = 20000) {
    const items = [];
    let cursor = null;
    do {
      const sep = path.includes('?') ? '&' : '?';
      const url = `${path}${sep}limit=${limit}${cursor ? `&cursor=${encodeURIComponent(cursor)}` : ''}`;
      const page = await getJson(url);
      items.push(...page[key]);
      cursor = page.next_cursor;
    } while (cursor && items.length < maxItems);
    return items;
  }

  // Images need the token too: fetch them as blobs and show object URLs.
  const blobUrls = new Map();
  async function imageUrl(path) {
    if (blobUrls.has(path)) return blobUrls.get(path);
    const res = await request(path);
    if (!res.ok) throw await failure(res);
    const url = URL.createObjectURL(await res.blob());
    blobUrls.set(path, url);
    return url;
  }

  function loadImage(url) {
    return new Promise((resolve, reject) => {
      const img = new Image();
      img.onload = () => resolve(img);
      img.onerror = () => reject(new Error('image did not load'));
      img.src = url;
    });
  }

  const enc = encodeURIComponent;
  const projectPath = (suffix = '') => `/v1/projects/${enc(state.project.id)}${suffix}`;

  // ---------------------------------------------------------------- geometry

  // The camera's optical axis (+z of the camera) in the world: R(q)'s third column.
  function opticalAxis(o) {
    const { qw: w, qx: x, qy: y, qz: z } = o;
    return [2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)];
  }

  // Heading on the plan in radians from +X towards +Y, or null when looking straight up/down.
  function heading(o) {
    const [dx, dy] = opticalAxis(o);
    if (Math.hypot(dx, dy) < 1e-6) return null;
    return Math.atan2(dy, dx);
  }

  // A level camera at heading `yaw` (radians from +X towards +Y), as world_from_camera:
  // camera z -> (cos, sin, 0), camera x -> (sin, -cos, 0), camera y -> (0, 0, -1).
  function levelOrientation(yaw) {
    const c = Math.cos(yaw);
    const s = Math.sin(yaw);
    const m = [
      [s, 0, c],
      [-c, 0, s],
      [0, -1, 0],
    ];
    return quaternionOf(m);
  }

  function quaternionOf(m) {
    const tr = m[0][0] + m[1][1] + m[2][2];
    let w, x, y, z;
    if (tr > 0) {
      const s = Math.sqrt(tr + 1) * 2;
      w = 0.25 * s;
      x = (m[2][1] - m[1][2]) / s;
      y = (m[0][2] - m[2][0]) / s;
      z = (m[1][0] - m[0][1]) / s;
    } else if (m[0][0] > m[1][1] && m[0][0] > m[2][2]) {
      const s = Math.sqrt(1 + m[0][0] - m[1][1] - m[2][2]) * 2;
      w = (m[2][1] - m[1][2]) / s;
      x = 0.25 * s;
      y = (m[0][1] + m[1][0]) / s;
      z = (m[0][2] + m[2][0]) / s;
    } else if (m[1][1] > m[2][2]) {
      const s = Math.sqrt(1 + m[1][1] - m[0][0] - m[2][2]) * 2;
      w = (m[0][2] - m[2][0]) / s;
      x = (m[0][1] + m[1][0]) / s;
      y = 0.25 * s;
      z = (m[1][2] + m[2][1]) / s;
    } else {
      const s = Math.sqrt(1 + m[2][2] - m[0][0] - m[1][1]) * 2;
      w = (m[1][0] - m[0][1]) / s;
      x = (m[0][2] + m[2][0]) / s;
      y = (m[1][2] + m[2][1]) / s;
      z = 0.25 * s;
    }
    return { qw: w, qx: x, qy: y, qz: z };
  }

  function pointInPolygon(x, y, poly) {
    let inside = false;
    for (let i = 0, j = poly.length - 1; i < poly.length; j = i++) {
      const [xi, yi] = poly[i];
      const [xj, yj] = poly[j];
      if (yi > y !== yj > y && x < ((xj - xi) * (y - yi)) / (yj - yi) + xi) inside = !inside;
    }
    return inside;
  }

  // Area centroid of a simple polygon (falls back to the vertex mean when degenerate).
  function centroid(poly) {
    let a = 0;
    let cx = 0;
    let cy = 0;
    for (let i = 0, j = poly.length - 1; i < poly.length; j = i++) {
      const f = poly[j][0] * poly[i][1] - poly[i][0] * poly[j][1];
      a += f;
      cx += (poly[j][0] + poly[i][0]) * f;
      cy += (poly[j][1] + poly[i][1]) * f;
    }
    if (Math.abs(a) < 1e-9) {
      const n = poly.length || 1;
      return [poly.reduce((s, p) => s + p[0], 0) / n, poly.reduce((s, p) => s + p[1], 0) / n, 0];
    }
    return [cx / (3 * a), cy / (3 * a), Math.abs(a / 2)];
  }

  const count = (n, word) => `${n} ${word}${n === 1 ? '' : 's'}`;
  const deg = (rad) => ((rad * 180) / Math.PI + 360) % 360;

  // ---------------------------------------------------------------- storeys

  function buildStoreys(spaces) {
    const byName = new Map();
    for (const s of spaces) {
      let st = byName.get(s.storey);
      if (!st) {
        st = { name: s.storey, elevation: s.elevation, zMin: Infinity, zMax: -Infinity, spaces: [] };
        byName.set(s.storey, st);
      }
      st.spaces.push(s);
      st.zMin = Math.min(st.zMin, s.z_min);
      st.zMax = Math.max(st.zMax, s.z_max);
      st.elevation = Math.min(st.elevation, s.elevation);
    }
    const storeys = [...byName.values()].sort((a, b) => a.elevation - b.elevation);
    if (storeys.length === 0) {
      storeys.push({ name: 'All', elevation: 0, zMin: -Infinity, zMax: Infinity, spaces: [], synthetic: true });
    }
    return storeys;
  }

  // The storey a point at height z belongs to: the one whose rooms' z range holds it, else the
  // highest one below it, else the lowest.
  function storeyOfZ(z) {
    const st = state.storeys;
    const within = st.find((s) => z >= s.zMin - 0.05 && z <= s.zMax + 0.05);
    if (within) return within.name;
    const below = st.filter((s) => s.elevation <= z);
    return (below.length ? below[below.length - 1] : st[0]).name;
  }

  function storeyOfKeyframe(kf) {
    if (kf.storey && state.storeys.some((s) => s.name === kf.storey)) return kf.storey;
    return storeyOfZ(kf.pose.position.z);
  }

  function storeyOfLocalization(loc) {
    if (loc.space && state.storeys.some((s) => s.name === loc.space.storey)) return loc.space.storey;
    return storeyOfZ(loc.pose.position.z);
  }

  // The room under a plan point on the current storey (client-side, for the prior's hint).
  function spaceAt(x, y) {
    const st = currentStorey();
    return st ? st.spaces.find((s) => pointInPolygon(x, y, s.footprint)) : undefined;
  }

  function currentStorey() {
    return state.storeys.find((s) => s.name === state.storey) || null;
  }

  // ---------------------------------------------------------------- projects

  async function loadProjects() {
    const list = $('projects');
    try {
      const answer = await getJson('/v1/projects');
      state.projects = answer.projects;
    } catch (err) {
      list.replaceChildren(li('muted', `Could not list projects: ${err.message}`));
      return;
    }
    renderProjects();
    const wanted = new URLSearchParams(location.search).get('project');
    if (wanted && state.projects.some((p) => p.id === wanted)) {
      await openProject(wanted);
    } else if (wanted) {
      setEmpty(`No project with id “${wanted}”.`);
    } else if (state.projects.length === 1) {
      await openProject(state.projects[0].id);
    }
  }

  function li(cls, text) {
    const el = document.createElement('li');
    if (cls) el.className = cls;
    el.textContent = text;
    return el;
  }

  function itemButton(title, sub, side, current) {
    const button = document.createElement('button');
    button.type = 'button';
    button.className = 'item';
    if (current) button.setAttribute('aria-current', 'true');
    const main = document.createElement('span');
    main.className = 'item-main';
    const t = document.createElement('span');
    t.className = 'item-title';
    t.textContent = title;
    main.append(t);
    if (sub) {
      const s = document.createElement('span');
      s.className = 'item-sub';
      s.textContent = sub;
      main.append(s);
    }
    button.append(main);
    if (side) {
      const s = document.createElement('span');
      s.className = 'item-side';
      s.textContent = side;
      button.append(s);
    }
    return button;
  }

  function renderProjects() {
    const list = $('projects');
    list.dataset.state = 'ready';
    if (state.projects.length === 0) {
      list.replaceChildren(li('muted', 'No projects yet. Create one with POST /v1/projects.'));
      return;
    }
    list.replaceChildren(
      ...state.projects.map((p) => {
        const c = p.counts;
        const button = itemButton(
          p.name,
          `${count(c.spaces, 'room')} · ${count(c.keyframes, 'keyframe')} · ${count(c.localizations, 'photo')}`,
          null,
          state.project && state.project.id === p.id,
        );
        button.dataset.project = p.id;
        button.addEventListener('click', () => openProject(p.id));
        const item = document.createElement('li');
        item.append(button);
        return item;
      }),
    );
  }

  async function openProject(id) {
    const url = new URL(location.href);
    url.searchParams.set('project', id);
    if (state.project && state.project.id !== id) url.searchParams.delete('localization');
    history.replaceState(null, '', url);
    closeDetail(true);
    state.selectedKf = null;
    state.selectedLoc = null;
    state.prior = null;
    setEmpty('Loading the project…');
    try {
      const base = `/v1/projects/${enc(id)}`;
      const [project, spaces, keyframes, localizations] = await Promise.all([
        getJson(base),
        getJson(`${base}/spaces`),
        getAll(`${base}/keyframes`, 'keyframes', 1000),
        getAll(`${base}/localizations`, 'localizations', 500, 5000),
      ]);
      state.project = project;
      state.spaces = spaces.spaces;
      state.keyframes = keyframes;
      state.localizations = localizations;
    } catch (err) {
      setEmpty(`Could not load the project: ${err.message}`);
      return;
    }
    const i = state.projects.findIndex((p) => p.id === id);
    if (i >= 0) state.projects[i] = state.project;
    state.storeys = buildStoreys(state.spaces);
    // Start on the storey with the most photos, else the one with the most keyframes.
    const score = (s) =>
      state.localizations.filter((l) => storeyOfLocalization(l) === s.name).length * 1000 +
      state.keyframes.filter((k) => storeyOfKeyframe(k) === s.name).length;
    state.storey = state.storeys.reduce((best, s) => (score(s) > score(best) ? s : best)).name;
    renderProjects();
    updatePriorOptions();
    $('storey-panel').hidden = false;
    $('layers-panel').hidden = false;
    $('photos-panel').hidden = false;
    $('upload-panel').hidden = false;
    selectStorey(state.storey);
    // ?project=ID&localization=ID opens a stored photo too (the link the page keeps).
    const wanted = new URLSearchParams(location.search).get('localization');
    if (wanted && state.localizations.some((l) => l.id === wanted)) await selectLocalization(wanted);
  }

  function setUrl(localization) {
    const url = new URL(location.href);
    if (localization) url.searchParams.set('localization', localization);
    else url.searchParams.delete('localization');
    history.replaceState(null, '', url);
  }

  function selectStorey(name) {
    state.storey = name;
    renderStoreys();
    renderCrumbs();
    fitView();
    renderPlan();
    renderPhotos();
  }

  function renderStoreys() {
    $('storeys').replaceChildren(
      ...state.storeys.map((s) => {
        const kfs = state.keyframes.filter((k) => storeyOfKeyframe(k) === s.name).length;
        const photos = state.localizations.filter((l) => storeyOfLocalization(l) === s.name).length;
        const sub = s.synthetic
          ? `${count(kfs, 'keyframe')} · ${count(photos, 'photo')}`
          : `${count(s.spaces.length, 'room')} · ${count(kfs, 'keyframe')} · ${count(photos, 'photo')}`;
        const side = s.synthetic ? '' : `${s.elevation >= 0 ? '+' : ''}${s.elevation.toFixed(2)} m`;
        const button = itemButton(s.synthetic ? 'Whole project' : s.name, sub, side, s.name === state.storey);
        button.dataset.storey = s.name;
        button.addEventListener('click', () => selectStorey(s.name));
        const item = document.createElement('li');
        item.append(button);
        return item;
      }),
    );
  }

  function renderCrumbs() {
    const crumbs = $('crumbs');
    const parts = [];
    if (state.project) {
      const p = document.createElement('strong');
      p.textContent = state.project.name;
      parts.push(p);
      const st = currentStorey();
      if (st && !st.synthetic) {
        const sep = document.createElement('span');
        sep.className = 'sep';
        sep.textContent = '/';
        const s = document.createElement('span');
        s.textContent = st.name;
        parts.push(sep, s);
      }
    }
    crumbs.replaceChildren(...parts);
  }

  function renderPhotos() {
    const locs = state.localizations.filter((l) => storeyOfLocalization(l) === state.storey);
    $('photos-count').textContent = `(${locs.length})`;
    const list = $('photos');
    if (locs.length === 0) {
      list.replaceChildren(li('muted', 'No localized photos on this storey yet.'));
      return;
    }
    list.replaceChildren(
      ...locs.slice(0, 100).map((l) => {
        const when = new Date(l.created_at);
        const room = l.space ? `${l.space.number} ${l.space.name}` : 'outside the rooms';
        const button = itemButton(
          room,
          `${when.toLocaleDateString()} ${when.toLocaleTimeString([], { hour: '2-digit', minute: '2-digit' })}`,
          l.refined ? `${l.inliers} inliers` : 'coarse',
          l.id === state.selectedLoc,
        );
        const dot = document.createElement('span');
        dot.className = `dot ${l.refined ? 'refined' : 'coarse'}`;
        button.prepend(dot);
        button.dataset.localization = l.id;
        button.addEventListener('click', () => selectLocalization(l.id));
        const item = document.createElement('li');
        item.append(button);
        return item;
      }),
    );
  }

  function setEmpty(text) {
    $('plan-empty').hidden = !text;
    $('plan-empty-text').textContent = text || '';
    if (text) {
      $('plan').replaceChildren();
      $('plan-title').hidden = true;
      $('plan-tools').hidden = true;
    }
  }

  // ---------------------------------------------------------------- plan view

  function planSize() {
    const r = $('plan-wrap').getBoundingClientRect();
    return [Math.max(r.width, 100), Math.max(r.height, 100)];
  }

  function storeyBounds() {
    const st = currentStorey();
    const xs = [];
    const ys = [];
    if (st) for (const s of st.spaces) for (const [x, y] of s.footprint) xs.push(x), ys.push(y);
    if (xs.length === 0) {
      for (const k of state.keyframes) if (storeyOfKeyframe(k) === state.storey) xs.push(k.pose.position.x), ys.push(k.pose.position.y);
      for (const l of state.localizations) if (storeyOfLocalization(l) === state.storey) xs.push(l.pose.position.x), ys.push(l.pose.position.y);
    }
    if (xs.length === 0) return { minX: -5, maxX: 5, minY: -5, maxY: 5 };
    return { minX: Math.min(...xs), maxX: Math.max(...xs), minY: Math.min(...ys), maxY: Math.max(...ys) };
  }

  function fitView() {
    state.userMoved = false;
    const [w, h] = planSize();
    const b = storeyBounds();
    const bw = Math.max(b.maxX - b.minX, 1);
    const bh = Math.max(b.maxY - b.minY, 1);
    // Room for the title card at the top and the scale bar at the bottom.
    const scale = Math.min((w - 80) / bw, (h - 150) / bh);
    state.view = { cx: (b.minX + b.maxX) / 2, cy: (b.minY + b.maxY) / 2 - 8 / scale, scale: Math.max(scale, 1e-3) };
  }

  function toScreen(x, y) {
    const [w, h] = planSize();
    const v = state.view;
    return [w / 2 + (x - v.cx) * v.scale, h / 2 - (y - v.cy) * v.scale];
  }

  function toWorld(sx, sy) {
    const [w, h] = planSize();
    const v = state.view;
    return [v.cx + (sx - w / 2) / v.scale, v.cy - (sy - h / 2) / v.scale];
  }

  function el(name, attrs = {}, parent) {
    const e = document.createElementNS(SVG_NS, name);
    for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
    if (parent) parent.append(e);
    return e;
  }

  const f1 = (v) => v.toFixed(1);

  // Soft, distinct room fills (by room index).
  const ROOM_FILLS = ['#eef4fb', '#f1f7ee', '#fbf3ea', '#f4effa', '#eaf6f5', '#fbeff1', '#f6f5e8', '#edf0f7'];

  function renderPlan() {
    const svg = $('plan');
    const st = currentStorey();
    if (!state.project || !st) return;
    setEmpty(null);
    const [w, h] = planSize();
    svg.setAttribute('viewBox', `0 0 ${w} ${h}`);
    svg.classList.toggle('no-directions', !$('show-directions').checked);
    const parts = [];

    const defs = el('defs');
    const marker = el('marker', { id: 'arrow', viewBox: '0 0 10 10', refX: '8', refY: '5', markerWidth: '6', markerHeight: '6', orient: 'auto-start-reverse' }, defs);
    el('path', { d: 'M0 0 L10 5 L0 10 z', fill: '#7d8898' }, marker);
    parts.push(defs);

    parts.push(el('rect', { class: 'paper', x: 0, y: 0, width: w, height: h }));
    parts.push(grid(w, h));

    // Rooms
    const rooms = el('g', { class: 'spaces' });
    st.spaces.forEach((s, i) => {
      const g = el('g', { class: 'space', 'data-number': s.number, 'data-name': s.name, 'data-id': s.id }, rooms);
      const d = s.footprint.map(([x, y], j) => `${j ? 'L' : 'M'}${toScreen(x, y).map(f1).join(' ')}`).join(' ') + ' Z';
      el('path', { d, fill: ROOM_FILLS[i % ROOM_FILLS.length] }, g);
      const title = el('title', {}, g);
      title.textContent = `${s.number} ${s.name}`;
    });
    parts.push(rooms);

    // Keyframes
    if ($('show-keyframes').checked) {
      const kfs = el('g', { class: 'keyframes' });
      const len = Math.min(18, Math.max(9, state.view.scale * 0.35));
      for (const k of state.keyframes) {
        if (storeyOfKeyframe(k) !== state.storey) continue;
        const p = k.pose.position;
        const [sx, sy] = toScreen(p.x, p.y);
        const g = el('g', { class: `kf${k.id === state.selectedKf ? ' selected' : ''}`, 'data-id': k.id }, kfs);
        const yaw = heading(k.pose.orientation);
        if (yaw !== null) {
          el('line', { class: 'kf-dir', x1: f1(sx), y1: f1(sy), x2: f1(sx + len * Math.cos(yaw)), y2: f1(sy - len * Math.sin(yaw)) }, g);
        }
        el('circle', { class: 'kf-dot', cx: f1(sx), cy: f1(sy), r: 3 }, g);
        el('title', {}, g).textContent = `Keyframe ${k.name}`;
        g.addEventListener('click', (e) => {
          e.stopPropagation();
          if (!state.swallowClick) selectKeyframe(k.id);
        });
      }
      parts.push(kfs);
    }

    // Room labels above the keyframes, below the photos.
    if ($('show-labels').checked) {
      const labels = el('g', { class: 'labels' });
      for (const s of st.spaces) {
        const [x, y, area] = centroid(s.footprint);
        const [sx, sy] = toScreen(x, y);
        const px = area * state.view.scale * state.view.scale;
        if (px < 900) continue;
        const number = el('text', { class: 'room-number', x: f1(sx), y: f1(sy - 2) }, labels);
        number.textContent = s.number;
        if (px > 4000 && s.name) {
          const name = el('text', { class: 'room-name', x: f1(sx), y: f1(sy + 12) }, labels);
          name.textContent = s.name;
        }
      }
      parts.push(labels);
    }

    // Localized photos (oldest first, so the newest draw on top)
    if ($('show-localizations').checked) {
      const locs = el('g', { class: 'localizations' });
      for (const l of [...state.localizations].reverse()) {
        if (storeyOfLocalization(l) !== state.storey) continue;
        locs.append(cameraGlyph(l));
      }
      parts.push(locs);
    }

    if (state.prior) parts.push(priorMarker(state.prior));
    parts.push(scaleBar(h));
    parts.push(axes(w, h));
    svg.replaceChildren(...parts);

    const kfCount = state.keyframes.filter((k) => storeyOfKeyframe(k) === state.storey).length;
    const locCount = state.localizations.filter((l) => storeyOfLocalization(l) === state.storey).length;
    const title = $('plan-title');
    title.replaceChildren();
    const strong = document.createElement('strong');
    strong.textContent = st.synthetic ? state.project.name : `${st.name}`;
    const sub = document.createElement('span');
    sub.textContent = st.synthetic
      ? `${count(kfCount, 'keyframe')} · ${count(locCount, 'photo')} (the project has no rooms)`
      : `Elevation ${st.elevation.toFixed(2)} m · ${count(st.spaces.length, 'room')} · ${count(kfCount, 'keyframe')} · ${count(locCount, 'photo')}`;
    title.append(strong, sub);
    title.hidden = false;
    $('plan-tools').hidden = false;
  }

  function grid(w, h) {
    const g = el('g', { class: 'grid' });
    const s = state.view.scale;
    // A grid step that is at least ~24 px: 0.5, 1, 2, 5, 10, ... metres.
    const steps = [0.25, 0.5, 1, 2, 5, 10, 20, 50, 100];
    const step = steps.find((m) => m * s >= 24) || 100;
    const [x0, y1] = toWorld(0, 0);
    const [x1, y0] = toWorld(w, h);
    const major = step * 5;
    for (let x = Math.ceil(x0 / step) * step; x <= x1; x += step) {
      const [sx] = toScreen(x, 0);
      const isMajor = Math.abs(x / major - Math.round(x / major)) < 1e-6;
      el('line', { class: `grid-line${isMajor ? ' major' : ''}`, x1: f1(sx), y1: 0, x2: f1(sx), y2: h }, g);
    }
    for (let y = Math.ceil(y0 / step) * step; y <= y1; y += step) {
      const [, sy] = toScreen(0, y);
      const isMajor = Math.abs(y / major - Math.round(y / major)) < 1e-6;
      el('line', { class: `grid-line${isMajor ? ' major' : ''}`, x1: 0, y1: f1(sy), x2: w, y2: f1(sy) }, g);
    }
    return g;
  }

  function scaleBar(h) {
    const s = state.view.scale;
    const lengths = [0.5, 1, 2, 5, 10, 20, 50, 100, 200];
    const m = lengths.find((l) => l * s >= 60) || 200;
    const px = m * s;
    const g = el('g', { class: 'scale-bar', transform: `translate(18 ${h - 28})` });
    el('rect', { class: 'scale-bg', x: -8, y: -18, width: px + 16, height: 30, rx: 6 }, g);
    el('line', { x1: 0, y1: 0, x2: px, y2: 0 }, g);
    el('line', { x1: 0, y1: -4, x2: 0, y2: 4 }, g);
    el('line', { x1: px, y1: -4, x2: px, y2: 4 }, g);
    el('text', { x: px / 2, y: -6, 'text-anchor': 'middle' }, g).textContent = `${m} m`;
    return g;
  }

  function axes(w, h) {
    const g = el('g', { class: 'axes', transform: `translate(${w - 54} ${h - 22})` });
    el('line', { x1: 0, y1: 0, x2: 26, y2: 0 }, g);
    el('line', { x1: 0, y1: 0, x2: 0, y2: -26 }, g);
    el('text', { x: 30, y: 4 }, g).textContent = 'X';
    el('text', { x: -4, y: -31 }, g).textContent = 'Y';
    return g;
  }

  // A camera glyph: its field of view as a wedge, the position as a dot.
  function halfFov(loc) {
    const k = loc.intrinsics;
    const width = loc.image_size ? loc.image_size[0] : 2 * k.cx;
    const half = Math.atan2(width / 2, k.fx);
    return Math.min(Math.max(half, 0.15), 1.2);
  }

  function wedge(sx, sy, yaw, half, len) {
    const a = [sx + len * Math.cos(yaw + half), sy - len * Math.sin(yaw + half)];
    const b = [sx + len * Math.cos(yaw - half), sy - len * Math.sin(yaw - half)];
    return `M${f1(sx)} ${f1(sy)} L${f1(a[0])} ${f1(a[1])} L${f1(b[0])} ${f1(b[1])} Z`;
  }

  function cameraGlyph(l) {
    const p = l.pose.position;
    const [sx, sy] = toScreen(p.x, p.y);
    const kind = l.refined ? 'refined' : 'coarse';
    const classes = ['loc', kind];
    if (l.id === state.selectedLoc) classes.push('selected');
    if (l.id === state.freshLoc) classes.push('fresh');
    const g = el('g', {
      class: classes.join(' '),
      'data-id': l.id,
      'data-refined': String(l.refined),
      'data-space': l.space ? l.space.number : '',
      'data-x': p.x.toFixed(3),
      'data-y': p.y.toFixed(3),
    });
    const yaw = heading(l.pose.orientation);
    if (yaw !== null) el('path', { class: `glyph-fov ${kind}`, d: wedge(sx, sy, yaw, halfFov(l), 30) }, g);
    el('circle', { class: 'halo', cx: f1(sx), cy: f1(sy), r: 10 }, g);
    el('circle', { class: `glyph-dot ${kind}`, cx: f1(sx), cy: f1(sy), r: 5.5 }, g);
    const room = l.space ? `${l.space.number} ${l.space.name}` : 'no room';
    el('title', {}, g).textContent = `${l.refined ? 'Refined' : 'Coarse'} · ${room} · ${new Date(l.created_at).toLocaleString()}`;
    g.addEventListener('click', (e) => {
      e.stopPropagation();
      if (!state.swallowClick) selectLocalization(l.id);
    });
    return g;
  }

  function priorMarker(prior) {
    const [sx, sy] = toScreen(prior.x, prior.y);
    const g = el('g', { class: 'prior-marker' });
    el('path', { d: wedge(sx, sy, (prior.heading * Math.PI) / 180, 0.5, 34) }, g);
    el('circle', { cx: f1(sx), cy: f1(sy), r: 5 }, g);
    return g;
  }

  // Pan (drag), zoom (wheel, buttons), and picking the prior (drag from position to heading).
  // No pointer capture: it would retarget the clicks on glyphs to the SVG.
  function setupPlanInteraction() {
    const svg = $('plan');
    let drag = null;
    const local = (e) => {
      const r = svg.getBoundingClientRect();
      return [e.clientX - r.left, e.clientY - r.top];
    };
    svg.addEventListener('pointerdown', (e) => {
      if (!state.view || e.button !== 0) return;
      const [sx, sy] = local(e);
      if (state.picking) {
        e.preventDefault();
        const [x, y] = toWorld(sx, sy);
        drag = { mode: 'pick', x, y, sx, sy };
        setPrior(x, y, state.prior ? state.prior.heading : 0, true);
      } else {
        drag = { mode: 'pan', sx, sy, cx: state.view.cx, cy: state.view.cy, moved: false };
      }
    });
    window.addEventListener('pointermove', (e) => {
      if (!drag) return;
      const [sx, sy] = local(e);
      if (drag.mode === 'pan') {
        const dx = sx - drag.sx;
        const dy = sy - drag.sy;
        if (!drag.moved && Math.hypot(dx, dy) < 4) return;
        drag.moved = true;
        state.userMoved = true;
        svg.classList.add('panning');
        state.view.cx = drag.cx - dx / state.view.scale;
        state.view.cy = drag.cy + dy / state.view.scale;
        renderPlan();
      } else if (Math.hypot(sx - drag.sx, sy - drag.sy) > 6) {
        const yaw = Math.atan2(-(sy - drag.sy), sx - drag.sx);
        setPrior(drag.x, drag.y, Math.round(deg(yaw)), true);
      }
    });
    const end = () => {
      if (!drag) return;
      if (drag.mode === 'pick') {
        state.picking = false;
        $('pick-on-plan').setAttribute('aria-pressed', 'false');
        svg.classList.remove('picking');
        $('plan-hint').hidden = true;
      }
      // The click that ends a pick or a pan selects nothing.
      if (drag.mode === 'pick' || drag.moved) {
        state.swallowClick = true;
        setTimeout(() => (state.swallowClick = false), 0);
      }
      svg.classList.remove('panning');
      drag = null;
    };
    window.addEventListener('pointerup', end);
    window.addEventListener('pointercancel', end);
    svg.addEventListener(
      'wheel',
      (e) => {
        if (!state.view) return;
        e.preventDefault();
        const r = svg.getBoundingClientRect();
        zoomAt(e.clientX - r.left, e.clientY - r.top, Math.exp(-e.deltaY * 0.0015));
      },
      { passive: false },
    );
    $('zoom-in').addEventListener('click', () => zoomCentre(1.4));
    $('zoom-out').addEventListener('click', () => zoomCentre(1 / 1.4));
    $('zoom-fit').addEventListener('click', () => {
      fitView();
      renderPlan();
    });
    // The plan's size changes with the window and with the detail panel: refit unless the user
    // panned or zoomed.
    let size = '';
    new ResizeObserver(() => {
      const [w, h] = planSize();
      const now = `${Math.round(w)}x${Math.round(h)}`;
      if (now === size || !state.view) return;
      size = now;
      if (!state.userMoved) fitView();
      renderPlan();
    }).observe($('plan-wrap'));
  }

  function zoomCentre(factor) {
    const [w, h] = planSize();
    zoomAt(w / 2, h / 2, factor);
  }

  function zoomAt(sx, sy, factor) {
    state.userMoved = true;
    const [wx, wy] = toWorld(sx, sy);
    state.view.scale = Math.min(Math.max(state.view.scale * factor, 0.5), 2000);
    const [nx, ny] = toWorld(sx, sy);
    state.view.cx += wx - nx;
    state.view.cy += wy - ny;
    renderPlan();
  }

  // ---------------------------------------------------------------- detail: keyframe

  function selectKeyframe(id) {
    setUrl(null);
    state.selectedKf = id;
    state.selectedLoc = null;
    const kf = state.keyframes.find((k) => k.id === id);
    $('prior-keyframe-name').textContent = kf ? `(${kf.name})` : '(click one on the plan)';
    updatePriorOptions();
    renderPlan();
    renderPhotos();
    if (!kf) return;
    const token = ++state.detailToken;
    openDetail('Keyframe', kf.name);
    const body = $('detail-body');
    const img = document.createElement('img');
    img.className = 'kf-image';
    img.alt = `Keyframe ${kf.name}`;
    img.width = kf.width;
    img.height = kf.height;
    body.append(img);
    imageUrl(projectPath(`/keyframes/${kf.id}/image`))
      .then((url) => {
        if (token === state.detailToken) img.src = url;
      })
      .catch(() => img.replaceWith(paragraph('muted', 'The image could not be loaded.')));
    const p = kf.pose.position;
    const yaw = heading(kf.pose.orientation);
    const axis = opticalAxis(kf.pose.orientation);
    const pitch = (Math.asin(Math.max(-1, Math.min(1, axis[2]))) * 180) / Math.PI;
    body.append(
      kv([
        ['Position', `x ${p.x.toFixed(3)} · y ${p.y.toFixed(3)} · z ${p.z.toFixed(3)} m`],
        ['Heading', yaw === null ? 'straight up or down' : `${deg(yaw).toFixed(1)}° from +X, pitch ${pitch.toFixed(1)}°`],
        ['Room', kf.space ? `${kf.space}${kf.storey ? ` (${kf.storey})` : ''}` : '—'],
        ['Image', `${kf.width} × ${kf.height} px, fx ${kf.intrinsics.fx.toFixed(1)}`],
        ['Features', `${kf.feature_count} ORB features lifted to 3D`],
        ['Path', kf.path === null ? '—' : `${kf.path} #${kf.path_index}`],
        ['Id', String(kf.id)],
      ]),
    );
    const use = document.createElement('button');
    use.type = 'button';
    use.className = 'secondary';
    use.textContent = 'Use as the starting pose';
    use.addEventListener('click', () => {
      $('prior-keyframe').checked = true;
      updatePriorOptions();
      $('photo-input').focus();
    });
    body.append(use);
  }

  // ---------------------------------------------------------------- detail: localization

  async function selectLocalization(id) {
    setUrl(id);
    state.selectedLoc = id;
    state.selectedKf = null;
    const loc = state.localizations.find((l) => l.id === id);
    if (loc && storeyOfLocalization(loc) !== state.storey) {
      selectStorey(storeyOfLocalization(loc));
    } else {
      renderPlan();
      renderPhotos();
    }
    const token = ++state.detailToken;
    openDetail('Localized photo', loc && loc.space ? `${loc.space.number} ${loc.space.name}` : 'Localized photo');
    const body = $('detail-body');
    body.append(paragraph('muted', 'Loading…'));
    let detail;
    try {
      detail = await getJson(projectPath(`/localizations/${enc(id)}`));
    } catch (err) {
      if (token === state.detailToken) body.replaceChildren(paragraph('status error', err.message));
      return;
    }
    if (token !== state.detailToken) return;
    renderLocalizationDetail(detail, token);
  }

  function paragraph(cls, text) {
    const p = document.createElement('p');
    p.className = cls;
    p.textContent = text;
    return p;
  }

  function kv(rows) {
    const dl = document.createElement('dl');
    dl.className = 'kv';
    for (const [k, v] of rows) {
      const dt = document.createElement('dt');
      dt.textContent = k;
      const dd = document.createElement('dd');
      dd.textContent = v;
      dl.append(dt, dd);
    }
    return dl;
  }

  function fact(label, value, unit) {
    const d = document.createElement('div');
    d.className = 'fact';
    const k = document.createElement('span');
    k.className = 'k';
    k.textContent = label;
    const v = document.createElement('span');
    v.className = 'v';
    v.textContent = value;
    if (unit) {
      const u = document.createElement('span');
      u.className = 'u';
      u.textContent = unit;
      v.append(u);
    }
    d.append(k, v);
    return d;
  }

  const REASONS = {
    no_keyframes: 'the project has no keyframes',
    too_few_matches: 'too few feature matches with the keyframes tried',
    too_few_inliers: 'no pose agreed with enough matches',
    weak_support: 'too few of the re-matched features agree with the pose',
    inliers_clustered: 'the agreeing matches cover too little of the photo',
    ill_conditioned: 'the matches leave the camera position undetermined',
    ambiguous_pose: 'the matches lie on one plane, and a mirrored pose fits them as well',
    steered_by_few: 'a few matches from elsewhere, not the main ones, decided the pose',
    ambiguous_place: 'two places fit the photo equally well',
    no_place_found: 'place recognition found no place that fits',
    pnp_failed: 'PnP failed',
    features_failed: 'no features could be extracted',
    refine_disabled: 'refinement was turned off',
  };

  function renderLocalizationDetail(d, token) {
    const body = $('detail-body');
    body.replaceChildren();
    body.dataset.localization = d.id;

    const head = document.createElement('p');
    const badge = document.createElement('span');
    badge.className = `badge ${d.refined ? 'refined' : 'coarse'}`;
    badge.textContent = d.refined ? 'Refined' : 'Coarse pose only';
    head.append(badge);
    const when = document.createElement('span');
    when.className = 'muted';
    when.textContent = `  ${new Date(d.created_at).toLocaleString()} · coarse pose from ${{ prior: 'a prior', posenet: 'PoseNet', retrieval: 'place recognition' }[d.coarse_source] || d.coarse_source}`;
    head.append(when);
    body.append(head);
    if (!d.refined && d.reason) body.append(paragraph('hint warn', `Not refined: ${REASONS[d.reason] || d.reason}.`));

    // The photo beside the keyframe it matched best, with the inliers between them.
    const pair = document.createElement('div');
    pair.className = 'pair';
    const captions = document.createElement('div');
    captions.className = 'pair-captions';
    const capPhoto = document.createElement('span');
    capPhoto.textContent = `Photo (${d.image_width} × ${d.image_height})`;
    const capKf = document.createElement('span');
    captions.append(capPhoto, capKf);
    const canvas = document.createElement('canvas');
    canvas.id = 'match-canvas';
    pair.append(captions, canvas);
    const tabs = document.createElement('div');
    tabs.className = 'tabs';
    body.append(pair, tabs);

    const draw = async (index) => {
      const m = d.matches[index];
      for (const [i, b] of [...tabs.children].entries()) b.setAttribute('aria-pressed', String(i === index));
      capKf.textContent = m ? `Keyframe ${m.keyframe_name} · ${m.inliers.length} inliers` : '';
      try {
        const [photo, kf] = await Promise.all([
          imageUrl(projectPath(`/localizations/${enc(d.id)}/thumbnail`)).then(loadImage),
          m ? imageUrl(projectPath(`/keyframes/${m.keyframe_id}/image`)).then(loadImage) : null,
        ]);
        if (token !== state.detailToken) return;
        drawPair(canvas, photo, kf, m ? m.inliers : [], d.thumbnail_scale);
        canvas.dataset.lines = String(m ? Math.min(m.inliers.length, MAX_MATCH_LINES) : 0);
      } catch (err) {
        if (token === state.detailToken) pair.replaceChildren(paragraph('muted', `Images could not be loaded: ${err.message}`));
      }
    };
    d.matches.forEach((m, i) => {
      const b = document.createElement('button');
      b.type = 'button';
      b.textContent = `${m.keyframe_name} · ${m.inliers.length}`;
      b.title = `Inliers with keyframe ${m.keyframe_name}`;
      b.addEventListener('click', () => draw(i));
      tabs.append(b);
    });
    if (d.matches.length < 2) tabs.hidden = true;
    draw(0);

    const facts = document.createElement('div');
    facts.className = 'facts';
    facts.append(
      fact('Error', d.reprojection_error_px === null ? '—' : d.reprojection_error_px.toFixed(2), 'px'),
      fact('Inliers', String(d.inliers), d.correspondences ? `/ ${d.correspondences}` : ''),
      fact('Time', d.timings_ms.total.toFixed(0), 'ms'),
    );
    body.append(facts);

    const p = d.pose.position;
    const yaw = heading(d.pose.orientation);
    const k = d.intrinsics;
    const rows = [
      ['Room', d.space ? `${d.space.number} ${d.space.name} (${d.space.storey})` : 'outside every room'],
      ['Position', `x ${p.x.toFixed(3)} · y ${p.y.toFixed(3)} · z ${p.z.toFixed(3)} m`],
      ['Heading', yaw === null ? 'straight up or down' : `${deg(yaw).toFixed(1)}° from +X`],
      ['Inlier ratio', `${(d.inlier_ratio * 100).toFixed(1)} %`],
      ['Intrinsics', `fx ${k.fx.toFixed(1)} fy ${k.fy.toFixed(1)} cx ${k.cx.toFixed(1)} cy ${k.cy.toFixed(1)} (${k.source})`],
      ['Keyframes', d.keyframes.map((kf) => `${kf.name} ${kf.inliers}/${kf.matches}`).join(', ') || '—'],
    ];
    if (d.model_sha256) rows.push(['Model', d.model_sha256.slice(0, 12)]);
    rows.push(['Id', d.id]);
    body.append(kv(rows));

    const h = document.createElement('h3');
    h.textContent = 'Timings';
    body.append(h, timings(d.timings_ms));
  }

  function timings(t) {
    const box = document.createElement('div');
    box.className = 'timings';
    const max = Math.max(t.total, 1e-6);
    for (const stage of ['decode', 'coarse', 'features', 'matching', 'pnp', 'total']) {
      const name = document.createElement('span');
      name.textContent = stage;
      const track = document.createElement('span');
      const bar = document.createElement('span');
      bar.className = `bar${stage === 'total' ? ' total' : ''}`;
      bar.style.display = 'block';
      bar.style.width = `${Math.max((t[stage] / max) * 100, 0.5)}%`;
      track.append(bar);
      const ms = document.createElement('span');
      ms.className = 'ms';
      ms.textContent = `${t[stage].toFixed(1)} ms`;
      box.append(name, track, ms);
    }
    return box;
  }

  // Both images at one height, side by side, and a line per inlier (a sample when many).
  function drawPair(canvas, photo, kf, inliers, thumbScale) {
    const cssWidth = canvas.parentElement.clientWidth || 600;
    const gap = 10;
    const aspectP = photo.naturalWidth / photo.naturalHeight;
    const aspectK = kf ? kf.naturalWidth / kf.naturalHeight : 0;
    const hgt = Math.min(360, (cssWidth - (kf ? gap : 0)) / (aspectP + aspectK));
    const wP = hgt * aspectP;
    const wK = hgt * aspectK;
    const totalW = wP + (kf ? gap + wK : 0);
    const dpr = window.devicePixelRatio || 1;
    canvas.width = Math.round(cssWidth * dpr);
    canvas.height = Math.round(hgt * dpr);
    canvas.style.height = `${hgt}px`;
    const ctx = canvas.getContext('2d');
    ctx.scale(dpr, dpr);
    const x0 = (cssWidth - totalW) / 2;
    ctx.drawImage(photo, x0, 0, wP, hgt);
    if (!kf) return;
    const xK = x0 + wP + gap;
    ctx.drawImage(kf, xK, 0, wK, hgt);
    // uv_in_photo is in the uploaded photo's pixels: thumbnail_scale takes it to the thumbnail's.
    const sP = (thumbScale * hgt) / photo.naturalHeight;
    const sK = hgt / kf.naturalHeight;
    const step = Math.max(1, Math.ceil(inliers.length / MAX_MATCH_LINES));
    ctx.lineWidth = 1;
    for (let i = 0; i < inliers.length; i += step) {
      const m = inliers[i];
      const ax = x0 + m.uv_in_photo[0] * sP;
      const ay = m.uv_in_photo[1] * sP;
      const bx = xK + m.uv_in_keyframe[0] * sK;
      const by = m.uv_in_keyframe[1] * sK;
      const hue = Math.round((m.uv_in_photo[1] / (photo.naturalHeight / thumbScale)) * 300) % 360;
      ctx.strokeStyle = `hsla(${hue}, 85%, 55%, 0.7)`;
      ctx.beginPath();
      ctx.moveTo(ax, ay);
      ctx.lineTo(bx, by);
      ctx.stroke();
      ctx.fillStyle = `hsl(${hue}, 85%, 50%)`;
      ctx.beginPath();
      ctx.arc(ax, ay, 2, 0, Math.PI * 2);
      ctx.arc(bx, by, 2, 0, Math.PI * 2);
      ctx.fill();
    }
  }

  function openDetail(kind, title) {
    $('detail').hidden = false;
    $('detail-kind').textContent = kind;
    $('detail-title').textContent = title;
    $('detail-body').replaceChildren();
    delete $('detail-body').dataset.localization;
  }

  function closeDetail(keepUrl) {
    if (keepUrl !== true) setUrl(null);
    $('detail').hidden = true;
    state.detailToken++;
    const hadSelection = state.selectedLoc || state.selectedKf;
    state.selectedLoc = null;
    state.selectedKf = null;
    if (state.view && hadSelection) {
      renderPlan();
      renderPhotos();
    }
  }

  // ---------------------------------------------------------------- upload

  function priorMode() {
    const checked = document.querySelector('input[name="prior"]:checked');
    return checked ? checked.value : null;
  }

  function updatePriorOptions() {
    const hasModel = !!(state.project && state.project.model);
    $('prior-keyframe').disabled = state.selectedKf === null;
    let mode = priorMode();
    if (!mode || (mode === 'keyframe' && state.selectedKf === null)) {
      mode = 'model';
      $(`prior-${mode}`).checked = true;
    }
    $('prior-plan-fields').hidden = mode !== 'plan';
    $('no-model-hint').hidden = hasModel;
  }

  function setPrior(x, y, headingDeg, fromPlan) {
    const st = currentStorey();
    const zDefault = st && Number.isFinite(st.elevation) ? st.elevation + 1.5 : 1.5;
    const z = $('prior-z').value === '' ? zDefault : Number($('prior-z').value);
    state.prior = { x, y, z, heading: headingDeg };
    if (fromPlan) {
      $('prior-x').value = x.toFixed(2);
      $('prior-y').value = y.toFixed(2);
      $('prior-z').value = z.toFixed(2);
      $('prior-heading').value = String(Math.round(headingDeg));
      $('prior-plan').checked = true;
      updatePriorOptions();
      const room = spaceAt(x, y);
      setStatus(room ? `Starting pose in ${room.number} ${room.name}.` : 'Starting pose set.', '');
    }
    renderPlan();
  }

  function priorFromFields() {
    const x = parseFloat($('prior-x').value);
    const y = parseFloat($('prior-y').value);
    const z = parseFloat($('prior-z').value);
    const h = parseFloat($('prior-heading').value);
    if (![x, y, z, h].every(Number.isFinite)) return null;
    return { x, y, z, heading: h };
  }

  function setStatus(text, kind) {
    const s = $('upload-status');
    s.textContent = text;
    s.className = `status ${kind || ''}`;
  }

  async function intrinsicsFor(file) {
    const fx = parseFloat($('k-fx').value);
    if (!Number.isFinite(fx)) return null;
    let fy = parseFloat($('k-fy').value);
    let cx = parseFloat($('k-cx').value);
    let cy = parseFloat($('k-cy').value);
    if (!Number.isFinite(fy)) fy = fx;
    if (!Number.isFinite(cx) || !Number.isFinite(cy)) {
      // The principal point defaults to the image centre.
      const bitmap = await createImageBitmap(file);
      if (!Number.isFinite(cx)) cx = (bitmap.width - 1) / 2;
      if (!Number.isFinite(cy)) cy = (bitmap.height - 1) / 2;
      bitmap.close();
    }
    return { fx, fy, cx, cy };
  }

  async function submitPhoto(event) {
    event.preventDefault();
    const file = $('photo-input').files[0];
    if (!file) {
      setStatus('Choose a photo first.', 'error');
      return;
    }
    const form = new FormData();
    form.append('image', file, file.name);
    try {
      const k = await intrinsicsFor(file);
      if (k) form.append('intrinsics', JSON.stringify(k));
    } catch (_) {
      setStatus('The photo could not be read.', 'error');
      return;
    }
    const mode = priorMode();
    if (mode === 'keyframe') {
      const kf = state.keyframes.find((k) => k.id === state.selectedKf);
      if (!kf) {
        setStatus('Click a keyframe on the plan first.', 'error');
        return;
      }
      form.append('prior', JSON.stringify(kf.pose));
    } else if (mode === 'plan') {
      const prior = priorFromFields();
      if (!prior) {
        setStatus('Give the starting pose: pick it on the plan, or type x, y, z and heading.', 'error');
        return;
      }
      form.append(
        'prior',
        JSON.stringify({
          position: { x: prior.x, y: prior.y, z: prior.z },
          orientation: levelOrientation((prior.heading * Math.PI) / 180),
        }),
      );
    }
    form.append('options', JSON.stringify({ store: true }));

    const button = $('localize-button');
    button.disabled = true;
    setStatus('Localizing…', '');
    let answer;
    try {
      for (let attempt = 0; ; attempt++) {
        const res = await request(projectPath('/localize'), { method: 'POST', body: form });
        if (res.ok) {
          answer = await res.json();
          break;
        }
        const err = await failure(res);
        if (err.status === 503 && attempt < 3) {
          const wait = Math.min(Number(err.retryAfter) || 1, 10);
          setStatus(`The service is busy; retrying in ${wait} s…`, 'warn');
          await new Promise((r) => setTimeout(r, wait * 1000));
          continue;
        }
        throw err;
      }
    } catch (err) {
      setStatus(`Not localized: ${err.message}`, 'error');
      return;
    } finally {
      button.disabled = false;
    }
    const room = answer.space ? `${answer.space.number} ${answer.space.name}` : 'outside every room';
    if (answer.refined) {
      const err = answer.reprojection_error_px === null ? '' : ` · ${answer.reprojection_error_px.toFixed(2)} px`;
      setStatus(`Refined in ${room} · ${answer.inliers} inliers${err} · ${answer.timings_ms.total.toFixed(0)} ms`, 'ok');
    } else {
      setStatus(`Coarse pose only (${REASONS[answer.reason] || answer.reason}) · ${room}`, 'warn');
    }
    state.localizations.unshift(answer);
    state.freshLoc = answer.id;
    if (state.project) state.project.counts.localizations += 1;
    renderProjects();
    renderStoreys();
    await selectLocalization(answer.id);
  }

  function setupUpload() {
    const input = $('photo-input');
    input.addEventListener('change', () => {
      const file = input.files[0];
      $('file-label').textContent = file ? file.name : 'Choose a photo (JPEG or PNG)…';
      $('file-drop').classList.toggle('has-file', !!file);
    });
    const drop = $('file-drop');
    drop.addEventListener('dragover', () => drop.classList.add('drag'));
    drop.addEventListener('dragleave', () => drop.classList.remove('drag'));
    drop.addEventListener('drop', () => drop.classList.remove('drag'));
    for (const radio of document.querySelectorAll('input[name="prior"]')) {
      radio.addEventListener('change', updatePriorOptions);
    }
    $('pick-on-plan').addEventListener('click', () => {
      state.picking = !state.picking;
      $('pick-on-plan').setAttribute('aria-pressed', String(state.picking));
      $('plan').classList.toggle('picking', state.picking);
      const hint = $('plan-hint');
      hint.textContent = 'Press where the photo was taken and drag towards where it looks';
      hint.hidden = !state.picking;
    });
    for (const id of ['prior-x', 'prior-y', 'prior-z', 'prior-heading']) {
      $(id).addEventListener('input', () => {
        const p = priorFromFields();
        if (p) {
          state.prior = p;
          if (state.view) renderPlan();
        }
      });
    }
    $('upload-form').addEventListener('submit', submitPhoto);
  }

  // ---------------------------------------------------------------- start

  function start() {
    for (const id of ['show-keyframes', 'show-directions', 'show-localizations', 'show-labels']) {
      $(id).addEventListener('change', () => state.view && renderPlan());
    }
    $('detail-close').addEventListener('click', () => closeDetail());
    document.addEventListener('keydown', (e) => {
      if (e.key === 'Escape' && !$('token-dialog').open) closeDetail();
    });
    $('sign-out').addEventListener('click', () => {
      sessionStorage.removeItem(TOKEN_KEY);
      location.reload();
    });
    setupPlanInteraction();
    setupUpload();
    showAuthState();
    loadProjects();
  }

  start();
})();
