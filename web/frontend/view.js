// The 3D view: a thin renderer of the primitives tether-web computes (world frame, mm, z up).
import * as THREE from "three";
import { OrbitControls } from "three/addons/controls/OrbitControls.js";
import { LineSegments2 } from "three/addons/lines/LineSegments2.js";
import { LineSegmentsGeometry } from "three/addons/lines/LineSegmentsGeometry.js";
import { LineMaterial } from "three/addons/lines/LineMaterial.js";

const MM = 0.001;  // three's units here are metres
const INSET = { share_w: 0.36, share_h: 0.42, margin_px: 10, fov: 30 };
// A software renderer (no GPU: SwiftShader, llvmpipe) draws on the CPUs tetherd runs on. There the view renders
// without multisampling and at most this often, so a page left open cannot starve the motion loop.
const SOFTWARE_RENDER_MS = 100;

function softwareWebGL() {
  const gl = document.createElement("canvas").getContext("webgl2");
  if (!gl) return false;
  const info = gl.getExtension("WEBGL_debug_renderer_info");
  const name = info ? gl.getParameter(info.UNMASKED_RENDERER_WEBGL) : "";
  const lose = gl.getExtension("WEBGL_lose_context");
  if (lose) lose.loseContext();
  return /swiftshader|llvmpipe|softpipe|software/i.test(name);
}

function color(c) { return new THREE.Color(c); }
function metres(p) { return new THREE.Vector3(p[0] * MM, p[1] * MM, p[2] * MM); }

export class View {
  constructor(element) {
    this.software = softwareWebGL();
    this.minRenderMs = this.software ? SOFTWARE_RENDER_MS : 0;
    this.lastRender = 0;
    this.renderer = new THREE.WebGLRenderer({ antialias: !this.software, preserveDrawingBuffer: true });
    this.renderer.setPixelRatio(window.devicePixelRatio);
    element.appendChild(this.renderer.domElement);
    this.scene = new THREE.Scene();
    this.scene.background = color("#15171c");
    this.camera = new THREE.PerspectiveCamera(45, 1, 0.01, 200);
    this.camera.up.set(0, 0, 1);
    this.insetCamera = new THREE.PerspectiveCamera(INSET.fov, 1, 0.001, 200);
    this.insetCamera.up.set(0, 0, 1);
    this.inset = null;  // {center_mm, radius_mm}: the close-up the scene asks for, or none
    this.insetBox = document.createElement("div");
    this.insetBox.className = "inset"; this.insetBox.hidden = true;
    this.insetBox.textContent = "printed part, close up";
    element.appendChild(this.insetBox);
    this.controls = new OrbitControls(this.camera, this.renderer.domElement);
    this.scene.add(new THREE.AmbientLight(0xffffff, 0.6));
    const sun = new THREE.DirectionalLight(0xffffff, 1.6); sun.position.set(2, -3, 5); this.scene.add(sun);
    this.grid = null;
    this.followRadius = Infinity;
    this.objects = new Map();
    this.fatMaterials = new Set();  // lines with a width in pixels need the viewport's size
    this.frames = 0;
    this.element = element;
    new ResizeObserver(() => this.resize()).observe(element);
    this.resize();
    // Rendered on demand (a new frame, a camera move, a resize), never in a free-running loop: software WebGL
    // on the machine that runs tetherd must not take the CPU the motion loop needs.
    this.queued = false;
    this.controls.addEventListener("change", () => this.render());
    window.tether.view = this;
  }

  render() {
    if (this.queued) return;
    this.queued = true;
    const wait = this.lastRender + this.minRenderMs - performance.now();
    const paint = () => requestAnimationFrame(() => {
      this.queued = false; this.lastRender = performance.now(); this.paint(); this.frames++;
    });
    if (wait > 0) setTimeout(paint, wait); else paint();
  }

  pass(camera, x, y, w, h) {
    this.renderer.setViewport(x, y, w, h);
    this.renderer.setScissor(x, y, w, h);
    for (const m of this.fatMaterials) m.resolution.set(w, h);
    this.renderer.render(this.scene, camera);
  }

  paint() {
    const w = this.element.clientWidth || 1, h = this.element.clientHeight || 1;
    this.renderer.setScissorTest(true);
    this.pass(this.camera, 0, 0, w, h);
    this.insetBox.hidden = !this.inset;
    if (this.inset) {
      const iw = Math.round(w * INSET.share_w), ih = Math.round(h * INSET.share_h), m = INSET.margin_px;
      this.aimInset(iw / ih);
      this.pass(this.insetCamera, m, m, iw, ih);
      Object.assign(this.insetBox.style, { left: `${m}px`, bottom: `${m}px`, width: `${iw}px`, height: `${ih}px` });
    }
    this.renderer.setScissorTest(false);
  }

  aimInset(aspect) {
    // The close-up looks at the part from the main camera's direction, near enough that the part fills it.
    const center = metres(this.inset.center_mm), radius = this.inset.radius_mm * MM;
    const direction = this.camera.position.clone().sub(this.controls.target).normalize();
    const fit = Math.sin(THREE.MathUtils.degToRad(INSET.fov) / 2) * Math.min(aspect, 1);
    this.insetCamera.aspect = aspect;
    this.insetCamera.position.copy(center).addScaledVector(direction, 1.15 * radius / fit);
    this.insetCamera.lookAt(center);
    this.insetCamera.near = radius / 50; this.insetCamera.far = radius * 200;
    this.insetCamera.updateProjectionMatrix();
  }

  resize() {
    const w = this.element.clientWidth || 1, h = this.element.clientHeight || 1;
    this.renderer.setSize(w, h, false);
    this.camera.aspect = w / h; this.camera.updateProjectionMatrix();
    this.render();
  }

  setScene(message) {
    for (const o of this.objects.values()) this.scene.remove(o);
    this.objects.clear();
    this.fatMaterials.clear();
    if (this.grid) this.scene.remove(this.grid);
    const [lo, hi] = message.extent_mm.map((p) => p.map((v) => v * MM));
    const size = Math.max(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2], 0.1);
    const [floor, cell] = message.floor_mm;
    this.grid = new THREE.GridHelper(floor * MM, Math.max(1, Math.round(floor / cell)), 0x444c58, 0x2a2f38);
    this.grid.rotation.x = Math.PI / 2;
    this.grid.position.set((lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]);
    this.grid.userData = { size: floor * MM, cell: cell * MM };
    this.scene.add(this.grid);
    const centre = new THREE.Vector3((lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, (lo[2] + hi[2]) / 2);
    this.controls.target.copy(centre);
    this.camera.position.set(centre.x + size * 1.1, centre.y - size * 1.5, centre.z + size * 0.8);
    this.camera.near = size / 1000; this.camera.far = size * 40; this.camera.updateProjectionMatrix();
    this.followRadius = size / 4;
    this.controls.update();
    this.render();
  }

  draw(frame) {
    // A frame may leave out the slow primitives (the path drawn so far): what it does not name stays as it was.
    for (const p of frame.primitives) {
      const old = this.objects.get(p.id);
      const object = this[p.kind](p, old);
      if (object !== old) { if (old) this.scene.remove(old); this.scene.add(object); this.objects.set(p.id, object); }
    }
    if (frame.focus_mm) this.follow(frame.focus_mm);
    this.inset = frame.inset || null;
    this.render();
  }

  follow(focus) {
    // Keep a walking robot in sight: once it is farther than followRadius from the orbit's centre, camera and
    // centre move with it (the grid stays, so the robot is seen crossing it).
    const target = this.controls.target, f = metres(focus), g = this.grid;
    if (Math.max(Math.abs(f.x - g.position.x), Math.abs(f.y - g.position.y)) > g.userData.size / 4) {
      // Far out on the floor: the grid moves under the robot by whole cells, so its lines stay where they were.
      g.position.x = Math.round(f.x / g.userData.cell) * g.userData.cell;
      g.position.y = Math.round(f.y / g.userData.cell) * g.userData.cell;
    }
    const dx = f.x - target.x, dy = f.y - target.y, far = Math.hypot(dx, dy);
    if (far <= this.followRadius) return;
    const shift = new THREE.Vector3(dx, dy, 0).multiplyScalar((far - this.followRadius) / far);
    target.add(shift); this.camera.position.add(shift);
    this.controls.update();
  }

  spheres(p, old) {
    const group = old && old.userData.count === p.centers_mm.length ? old : new THREE.Group();
    if (group !== old) {
      group.userData.count = p.centers_mm.length;
      const geometry = new THREE.SphereGeometry(p.radius_mm * MM, 16, 12);
      for (let i = 0; i < p.centers_mm.length; i++) group.add(new THREE.Mesh(geometry, new THREE.MeshStandardMaterial()));
    }
    group.children.forEach((mesh, i) => {
      mesh.position.copy(metres(p.centers_mm[i]));
      mesh.material.color.set(p.colors ? p.colors[i] : p.color);
    });
    return group;
  }

  cones(p, old) {
    // Each cone's tip at its point, opening upward (a nozzle).
    const group = old && old.userData.count === p.tips_mm.length ? old : new THREE.Group();
    if (group !== old) {
      group.userData.count = p.tips_mm.length;
      const geometry = new THREE.ConeGeometry(p.radius_mm * MM, p.height_mm * MM, 24);
      geometry.rotateX(-Math.PI / 2);  // three's cone points along +y; this one points down -z
      geometry.translate(0, 0, p.height_mm * MM / 2);
      for (let i = 0; i < p.tips_mm.length; i++) group.add(new THREE.Mesh(geometry, new THREE.MeshStandardMaterial()));
    }
    group.children.forEach((mesh, i) => {
      mesh.position.copy(metres(p.tips_mm[i]));
      mesh.material.color.set(p.colors ? p.colors[i] : p.color);
    });
    return group;
  }

  lines(points, colors, width, old) {
    // Segment pairs as 1-pixel lines, or with width_px as screen-space quads (WebGL draws lines 1 pixel wide).
    if (width) {
      const geometry = new LineSegmentsGeometry();
      if (points.length) { geometry.setPositions(points.flat().map((v) => v * MM)); geometry.setColors(colors); }
      if (old) { old.geometry.dispose(); old.geometry = geometry; old.visible = points.length > 0; return old; }
      const material = new LineMaterial({ linewidth: width, vertexColors: true, worldUnits: false });
      this.fatMaterials.add(material);
      const line = new LineSegments2(geometry, material);
      line.visible = points.length > 0;
      return line;
    }
    const geometry = new THREE.BufferGeometry();
    geometry.setAttribute("position", new THREE.Float32BufferAttribute(points.flat().map((v) => v * MM), 3));
    geometry.setAttribute("color", new THREE.Float32BufferAttribute(colors, 3));
    if (old) { old.geometry.dispose(); old.geometry = geometry; return old; }
    return new THREE.LineSegments(geometry, new THREE.LineBasicMaterial({ vertexColors: true }));
  }

  segments(p, old) {
    const points = [], colors = [];
    p.segments_mm.forEach((s, i) => {
      const c = color(p.colors[i]); points.push(s[0], s[1]); colors.push(c.r, c.g, c.b, c.r, c.g, c.b);
    });
    return this.lines(points, colors, p.width_px, old);
  }

  strokes(p, old) {
    // Each stroke as consecutive segments, so one object draws them all with the pen lifted between.
    const points = [], colors = [];
    p.strokes_mm.forEach((s, i) => {
      const c = color(p.colors ? p.colors[i] : p.color);
      for (let k = 0; k + 1 < s.length; k++) { points.push(s[k], s[k + 1]); colors.push(c.r, c.g, c.b, c.r, c.g, c.b); }
    });
    return this.lines(points, colors, p.width_px, old);
  }

  points(p, old) {
    const c = color(p.color), colors = p.points_mm.flatMap(() => [c.r, c.g, c.b]);
    const geometry = new THREE.BufferGeometry();
    geometry.setAttribute("position", new THREE.Float32BufferAttribute(p.points_mm.flat().map((v) => v * MM), 3));
    geometry.setAttribute("color", new THREE.Float32BufferAttribute(colors, 3));
    if (old) { old.geometry.dispose(); old.geometry = geometry; return old; }
    return new THREE.Points(geometry, new THREE.PointsMaterial({ size: p.size_mm * MM, vertexColors: true }));
  }
}
