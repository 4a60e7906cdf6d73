// The 3D view: a thin renderer of the primitives tether-web computes (machine frame, mm, z up).
import * as THREE from "three";
import { OrbitControls } from "three/addons/controls/OrbitControls.js";

const MM = 0.001;  // three's units here are metres

function color(c) { return new THREE.Color(c); }

export class View {
  constructor(element) {
    this.renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
    this.renderer.setPixelRatio(window.devicePixelRatio);
    element.appendChild(this.renderer.domElement);
    this.scene = new THREE.Scene();
    this.scene.background = color("#15171c");
    this.camera = new THREE.PerspectiveCamera(45, 1, 0.01, 200);
    this.camera.up.set(0, 0, 1);
    this.controls = new OrbitControls(this.camera, this.renderer.domElement);
    this.scene.add(new THREE.AmbientLight(0xffffff, 0.6));
    const sun = new THREE.DirectionalLight(0xffffff, 1.6); sun.position.set(2, -3, 5); this.scene.add(sun);
    this.grid = null;
    this.objects = new Map();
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
    requestAnimationFrame(() => { this.queued = false; this.renderer.render(this.scene, this.camera); this.frames++; });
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
    if (this.grid) this.scene.remove(this.grid);
    const [lo, hi] = message.extent_mm.map((p) => p.map((v) => v * MM));
    const size = Math.max(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2], 0.1);
    this.grid = new THREE.GridHelper(size * 1.5, 20, 0x444c58, 0x2a2f38);
    this.grid.rotation.x = Math.PI / 2;
    this.grid.position.set((lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]);
    this.scene.add(this.grid);
    const centre = new THREE.Vector3((lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, (lo[2] + hi[2]) / 2);
    this.controls.target.copy(centre);
    this.camera.position.set(centre.x + size * 1.1, centre.y - size * 1.5, centre.z + size * 0.8);
    this.camera.near = size / 1000; this.camera.far = size * 20; this.camera.updateProjectionMatrix();
    this.controls.update();
    this.render();
  }

  draw(primitives) {
    // A frame may leave out the slow primitives (the path drawn so far): what it does not name stays as it was.
    for (const p of primitives) {
      const old = this.objects.get(p.id);
      const object = this[p.kind](p, old);
      if (object !== old) { if (old) this.scene.remove(old); this.scene.add(object); this.objects.set(p.id, object); }
    }
    this.render();
  }

  spheres(p, old) {
    const group = old && old.userData.count === p.centers_mm.length ? old : new THREE.Group();
    if (group !== old) {
      group.userData.count = p.centers_mm.length;
      const geometry = new THREE.SphereGeometry(p.radius_mm * MM, 16, 12);
      for (let i = 0; i < p.centers_mm.length; i++) group.add(new THREE.Mesh(geometry, new THREE.MeshStandardMaterial()));
    }
    group.children.forEach((mesh, i) => {
      mesh.position.set(...p.centers_mm[i].map((v) => v * MM));
      mesh.material.color.set(p.colors ? p.colors[i] : p.color);
    });
    return group;
  }

  lineGeometry(points, colors) {
    const geometry = new THREE.BufferGeometry();
    geometry.setAttribute("position", new THREE.Float32BufferAttribute(points.flat().map((v) => v * MM), 3));
    geometry.setAttribute("color", new THREE.Float32BufferAttribute(colors, 3));
    return geometry;
  }

  replaceGeometry(object, geometry) { object.geometry.dispose(); object.geometry = geometry; return object; }

  segments(p, old) {
    const points = [], colors = [];
    p.segments_mm.forEach((s, i) => {
      const c = color(p.colors[i]); points.push(s[0], s[1]); colors.push(c.r, c.g, c.b, c.r, c.g, c.b);
    });
    const geometry = this.lineGeometry(points, colors);
    if (old) return this.replaceGeometry(old, geometry);
    return new THREE.LineSegments(geometry, new THREE.LineBasicMaterial({ vertexColors: true }));
  }

  strokes(p, old) {
    // Each stroke as consecutive segments, so one LineSegments draws them all with the pen lifted between.
    const points = [], colors = [];
    p.strokes_mm.forEach((s, i) => {
      const c = color(p.colors ? p.colors[i] : p.color);
      for (let k = 0; k + 1 < s.length; k++) { points.push(s[k], s[k + 1]); colors.push(c.r, c.g, c.b, c.r, c.g, c.b); }
    });
    const geometry = this.lineGeometry(points, colors);
    if (old) return this.replaceGeometry(old, geometry);
    return new THREE.LineSegments(geometry, new THREE.LineBasicMaterial({ vertexColors: true }));
  }

  points(p, old) {
    const c = color(p.color), colors = p.points_mm.flatMap(() => [c.r, c.g, c.b]);
    const geometry = this.lineGeometry(p.points_mm, colors);
    if (old) return this.replaceGeometry(old, geometry);
    return new THREE.Points(geometry, new THREE.PointsMaterial({ size: p.size_mm * MM, vertexColors: true }));
  }
}
