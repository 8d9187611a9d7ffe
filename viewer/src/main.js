// The labelled dense cloud and mesh of report.html: orbit, points or mesh, colour by label or
// photo colour, classes on and off, point size, cameras. The page carries everything (no network at view time): a JSON block
// `viewer-meta` and the points as base64 in `viewer-points` (see tasks/report/viewer_data.py for
// the layout). Points come sorted by class, so each class is one THREE.Points object to show or hide.
import * as THREE from 'three';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';

function decodeBase64(text) {
  const binary = atob(text.trim());
  const bytes = new Uint8Array(binary.length);
  for (let i = 0; i < binary.length; i++) bytes[i] = binary.charCodeAt(i);
  return bytes;
}

// Quantised positions (uint16 per axis in the cloud's box, n of them from byte `offset`) to float32.
function positions(bytes, offset, n, meta) {
  const quantised = new Uint16Array(bytes.buffer, bytes.byteOffset + offset, 3 * n);
  const out = new Float32Array(3 * n);
  const lo = meta.box_min;
  const step = meta.box_max.map((hi, axis) => (hi - lo[axis]) / 65535);
  for (let i = 0; i < 3 * n; i++) out[i] = lo[i % 3] + quantised[i] * step[i % 3];
  return out;
}

// The labelled mesh, one THREE.Mesh per class (see tasks/report/viewer_data.py mesh_payload).
function meshLayers(meta, scene) {
  const bytes = decodeBase64(document.getElementById('viewer-mesh').textContent);
  const { faces, vertices, classes } = meta.mesh;
  const indices = new Uint32Array(bytes.buffer, bytes.byteOffset, 3 * faces);
  const xyz = positions(bytes, 12 * faces, vertices, meta);
  const rgb = bytes.subarray(12 * faces + 6 * vertices, 12 * faces + 9 * vertices);
  const layers = {};
  for (const info of classes) {
    const geometry = new THREE.BufferGeometry();
    const v0 = info.vertex_start;
    const v1 = v0 + info.vertex_count;
    geometry.setAttribute('position', new THREE.BufferAttribute(xyz.subarray(3 * v0, 3 * v1), 3));
    geometry.setIndex(new THREE.BufferAttribute(indices.subarray(info.index_start, info.index_start + info.index_count), 1));
    geometry.computeVertexNormals();
    const colours = {
      label: new THREE.BufferAttribute(labelColours({ colour: info.colour, count: info.vertex_count }), 3, true),
      rgb: new THREE.BufferAttribute(rgb.subarray(3 * v0, 3 * v1), 3, true),
    };
    geometry.setAttribute('color', colours.label);
    const mesh = new THREE.Mesh(geometry, new THREE.MeshLambertMaterial({ vertexColors: true, side: THREE.DoubleSide }));
    mesh.visible = false;
    scene.add(mesh);
    layers[info.id] = { object: mesh, colours };
  }
  return layers;
}

function labelColours(classInfo) {
  const out = new Uint8Array(3 * classInfo.count);
  for (let i = 0; i < classInfo.count; i++) out.set(classInfo.colour, 3 * i);
  return out;
}

function cameraFrusta(cameras) {
  const vertices = [];
  for (const camera of cameras) {
    const [c, ...corners] = [camera.center, ...camera.corners];
    for (let k = 0; k < 4; k++) {
      vertices.push(...c, ...corners[k], ...corners[k], ...corners[(k + 1) % 4]);
    }
  }
  const geometry = new THREE.BufferGeometry();
  geometry.setAttribute('position', new THREE.Float32BufferAttribute(vertices, 3));
  return new THREE.LineSegments(geometry, new THREE.LineBasicMaterial({ color: 0xff9900 }));
}

function element(tag, attributes = {}, text = '') {
  const node = document.createElement(tag);
  for (const [key, value] of Object.entries(attributes)) node.setAttribute(key, value);
  if (text) node.textContent = text;
  return node;
}

function start(root) {
  const meta = JSON.parse(document.getElementById('viewer-meta').textContent);
  const canvasHolder = root.querySelector('.viewer-canvas');
  const probe = document.createElement('canvas');
  if (!(probe.getContext('webgl2') || probe.getContext('webgl'))) {
    canvasHolder.textContent = 'This browser cannot draw WebGL: the 3D viewer is off (the tables and pictures below still hold).';
    return;
  }
  const bytes = decodeBase64(document.getElementById('viewer-points').textContent);
  const n = meta.count;
  const xyz = positions(bytes, 0, n, meta);
  const rgb = bytes.subarray(6 * n, 9 * n);

  const renderer = new THREE.WebGLRenderer({ antialias: false, preserveDrawingBuffer: true });
  renderer.setPixelRatio(window.devicePixelRatio || 1);
  renderer.setClearColor(0x202020);
  canvasHolder.appendChild(renderer.domElement);
  const scene = new THREE.Scene();
  const camera = new THREE.PerspectiveCamera(50, 1, meta.radius / 1000, meta.radius * 100);
  camera.up.fromArray(meta.up);
  camera.position.fromArray(meta.eye);
  const controls = new OrbitControls(camera, renderer.domElement);
  controls.target.fromArray(meta.target);
  controls.update();

  const material = new THREE.PointsMaterial({ size: meta.point_size, vertexColors: true, sizeAttenuation: false });
  const layers = meta.classes.map((info) => {
    const geometry = new THREE.BufferGeometry();
    geometry.setAttribute('position', new THREE.BufferAttribute(xyz.subarray(3 * info.start, 3 * (info.start + info.count)), 3));
    const colours = {
      label: new THREE.BufferAttribute(labelColours(info), 3, true),
      rgb: new THREE.BufferAttribute(rgb.subarray(3 * info.start, 3 * (info.start + info.count)), 3, true),
    };
    geometry.setAttribute('color', colours.label);
    const points = new THREE.Points(geometry, material);
    scene.add(points);
    return { info, points, colours };
  });
  const frusta = cameraFrusta(meta.cameras);
  scene.add(frusta);
  const meshes = meshLayers(meta, scene);
  scene.add(new THREE.AmbientLight(0xffffff, 1.2));
  const light = new THREE.DirectionalLight(0xffffff, 1.8);
  camera.add(light);  // a light at the eye: the surface facing the viewer is lit
  scene.add(camera);
  let show = 'points';
  const classShown = {};
  const showLayers = () => {
    for (const layer of layers) {
      const on = classShown[layer.info.id] !== false;
      layer.points.visible = on && show !== 'mesh';
      if (meshes[layer.info.id]) meshes[layer.info.id].object.visible = on && show !== 'points';
    }
    for (const [id, mesh] of Object.entries(meshes)) {
      if (!layers.some((layer) => String(layer.info.id) === id)) mesh.object.visible = show !== 'points';
    }
  };

  const render = () => renderer.render(scene, camera);
  const resize = () => {
    const width = canvasHolder.clientWidth;
    const height = canvasHolder.clientHeight;
    renderer.setSize(width, height, false);
    renderer.domElement.style.width = `${width}px`;
    renderer.domElement.style.height = `${height}px`;
    camera.aspect = width / Math.max(height, 1);
    camera.updateProjectionMatrix();
    render();
  };
  controls.addEventListener('change', render);
  window.addEventListener('resize', resize);

  // the controls
  const panel = root.querySelector('.viewer-controls');
  const colourBy = element('select', { id: 'colour-by' });
  colourBy.append(element('option', { value: 'label' }, 'labels'), element('option', { value: 'rgb' }, 'photo colours'));
  colourBy.addEventListener('change', () => {
    for (const layer of [...layers.map((l) => ({ object: l.points, colours: l.colours })), ...Object.values(meshes)]) {
      layer.object.geometry.setAttribute('color', layer.colours[colourBy.value]);
    }
    render();
  });
  const colourRow = element('label', {}, 'colour by ');
  colourRow.appendChild(colourBy);
  panel.appendChild(colourRow);

  const showSelect = element('select', { id: 'show' });
  showSelect.append(element('option', { value: 'points' }, 'dense points'), element('option', { value: 'mesh' }, 'mesh'),
    element('option', { value: 'both' }, 'both'));
  showSelect.addEventListener('change', () => { show = showSelect.value; showLayers(); render(); });
  const showRow = element('label', {}, 'show ');
  showRow.appendChild(showSelect);
  panel.appendChild(showRow);

  const classList = element('fieldset');
  classList.appendChild(element('legend', {}, 'classes'));
  for (const layer of layers) {
    const row = element('label', { class: 'class-toggle' });
    const box = element('input', { type: 'checkbox', id: `class-${layer.info.name}` });
    box.checked = true;
    box.addEventListener('change', () => { classShown[layer.info.id] = box.checked; showLayers(); render(); });
    const swatch = element('span', { class: 'swatch' });
    swatch.style.background = `rgb(${layer.info.colour.join(',')})`;
    row.append(box, swatch, ` ${layer.info.name} (${layer.info.count.toLocaleString('en')})`);
    classList.appendChild(row);
  }
  panel.appendChild(classList);

  const size = element('input', { type: 'range', id: 'point-size', min: '1', max: '8', step: '0.5', value: String(meta.point_size) });
  size.addEventListener('input', () => { material.size = Number(size.value); render(); });
  const sizeRow = element('label', {}, 'point size ');
  sizeRow.appendChild(size);
  panel.appendChild(sizeRow);

  const showCameras = element('input', { type: 'checkbox', id: 'show-cameras' });
  showCameras.checked = true;
  showCameras.addEventListener('change', () => { frusta.visible = showCameras.checked; render(); });
  const camerasRow = element('label', {}, '');
  camerasRow.append(showCameras, ` cameras (${meta.cameras.length})`);
  panel.appendChild(camerasRow);

  showLayers();
  resize();
  root.dataset.ready = 'true';  // for tests and scripts: the first frame is drawn
}

document.querySelectorAll('.viewer').forEach(start);
