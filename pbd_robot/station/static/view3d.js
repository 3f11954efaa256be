// The 3-D view of the cell in the robot base frame (z up, metres): table, boxes, the arm as
// links between its joint origins (positions computed by the station's kinematics), the
// taught, planned and executed tool-tip paths, and the worst sample of the dry run.
import * as THREE from "three";
import { OrbitControls } from "/static/vendor/three/addons/OrbitControls.js";

export class View3D {
  constructor(el) {
    this.el = el;
    this.ok = false;
    try {
      this.renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
    } catch (e) {
      el.innerHTML = '<div class="nowebgl">This browser gives the page no WebGL: the 3-D view is off ' +
                     "(everything else works).</div>";
      return;
    }
    this.ok = true;
    this.renderer.setPixelRatio(window.devicePixelRatio || 1);
    el.appendChild(this.renderer.domElement);
    this.scene = new THREE.Scene();
    this.scene.background = new THREE.Color(0xe8edf3);
    this.camera = new THREE.PerspectiveCamera(45, 1, 0.01, 20);
    this.camera.up.set(0, 0, 1);
    this.camera.position.set(1.6, -1.4, 1.1);
    this.controls = new OrbitControls(this.camera, this.renderer.domElement);
    this.controls.target.set(0.35, 0.2, 0.15);
    this.controls.update();
    this.controls.addEventListener("change", () => this.changed());
    this.scene.add(new THREE.HemisphereLight(0xffffff, 0x667788, 2.2));
    const sun = new THREE.DirectionalLight(0xffffff, 1.6);
    sun.position.set(1, -2, 3);
    this.scene.add(sun);
    this.scene.add(new THREE.AxesHelper(0.2));
    this.paths = {};
    this.arm = null;
    this.worst = null;
    new ResizeObserver(() => this.resize()).observe(el);
    this.resize();
    // drawn only when something changed, at most maxFps times a second (10; the page sets 3
    // while teaching): a software-rendered WebGL (no GPU) drawing every animation frame would
    // take the CPU the live view needs
    this.dirty = true;
    this.maxFps = 10;
    let last = 0;
    const loop = (now) => {
      if (this.dirty && !(now - last < 1000 / this.maxFps)) {
        this.dirty = false;
        last = now;
        this.renderer.render(this.scene, this.camera);
      }
      requestAnimationFrame(loop);
    };
    loop();
  }

  changed() { this.dirty = true; }

  resize() {
    if (!this.ok) return;
    const w = this.el.clientWidth, h = this.el.clientHeight;
    this.renderer.setSize(w, h, false);
    this.camera.aspect = w / Math.max(h, 1);
    this.camera.updateProjectionMatrix();
    this.changed();
  }

  setCell(cell) {
    if (!this.ok) return;
    if (cell.table_z_m !== null && cell.table_z_m !== undefined) {
      const table = new THREE.Mesh(new THREE.BoxGeometry(1.6, 1.4, 0.02),
                                   new THREE.MeshStandardMaterial({ color: 0xb8a58a, roughness: 0.9 }));
      table.position.set(0.3, 0.2, cell.table_z_m - 0.01);
      this.scene.add(table);
      const grid = new THREE.GridHelper(1.6, 16, 0x8a7a66, 0x9c8d78);
      grid.rotation.x = Math.PI / 2;
      grid.position.set(0.3, 0.2, cell.table_z_m + 0.0005);
      this.scene.add(grid);
    }
    for (const b of cell.boxes) {
      const m = new THREE.Mesh(new THREE.BoxGeometry(...b.size_m),
                               new THREE.MeshStandardMaterial({ color: 0x8b9bb4, transparent: true, opacity: 0.85 }));
      m.matrixAutoUpdate = false;
      m.matrix.fromArray(b.T_base_box.flat()).transpose();
      this.scene.add(m);
    }
    this.setArm(cell.arm_links_m);
    this.changed();
  }

  setArm(points) {
    if (!this.ok || !points) return;
    if (!this.arm) {
      this.arm = new THREE.Group();
      this.armLinks = [];
      this.armJoints = [];
      const linkMat = new THREE.MeshStandardMaterial({ color: 0x9ca3af, metalness: 0.2, roughness: 0.5 });
      const jointMat = new THREE.MeshStandardMaterial({ color: 0x1e3a8a });
      for (let i = 0; i < points.length - 1; i++) {
        const r = i === points.length - 2 ? 0.012 : (i < 3 ? 0.05 : 0.04);
        const link = new THREE.Mesh(new THREE.CylinderGeometry(r, r, 1, 20), linkMat);
        this.arm.add(link); this.armLinks.push(link);
      }
      for (let i = 0; i < points.length; i++) {
        const j = new THREE.Mesh(new THREE.SphereGeometry(i === points.length - 1 ? 0.015 : 0.055, 20, 14), jointMat);
        this.arm.add(j); this.armJoints.push(j);
      }
      this.scene.add(this.arm);
    }
    const up = new THREE.Vector3(0, 1, 0);
    for (let i = 0; i < this.armLinks.length; i++) {
      const a = new THREE.Vector3(...points[i]), b = new THREE.Vector3(...points[i + 1]);
      const d = b.clone().sub(a), len = d.length();
      const link = this.armLinks[i];
      link.visible = len > 1e-4;
      if (!link.visible) continue;
      link.scale.set(1, len, 1);
      link.position.copy(a.clone().add(b).multiplyScalar(0.5));
      link.quaternion.setFromUnitVectors(up, d.normalize());
    }
    points.forEach((p, i) => this.armJoints[i].position.set(...p));
    this.changed();
  }

  setPath(name, points, color) {
    if (!this.ok) return;
    if (this.paths[name]) { this.scene.remove(this.paths[name]); this.paths[name].geometry.dispose(); }
    this.changed();
    if (!points || points.length < 2) { delete this.paths[name]; return; }
    const g = new THREE.BufferGeometry().setFromPoints(points.map((p) => new THREE.Vector3(...p)));
    const line = new THREE.Line(g, new THREE.LineBasicMaterial({ color, linewidth: 2 }));
    this.paths[name] = line;
    this.scene.add(line);
  }

  addPoints(name, points, color) {
    const old = this.paths[name] ? Array.from(this.paths[name].geometry.attributes.position.array) : [];
    const pts = [];
    for (let i = 0; i < old.length; i += 3) pts.push([old[i], old[i + 1], old[i + 2]]);
    this.setPath(name, pts.concat(points), color);
  }

  setWorst(p) {
    if (!this.ok) return;
    if (this.worst) this.scene.remove(this.worst);
    this.worst = null;
    this.changed();
    if (!p) return;
    this.worst = new THREE.Mesh(new THREE.SphereGeometry(0.012, 20, 14), new THREE.MeshBasicMaterial({ color: 0xdc2626 }));
    this.worst.position.set(...p);
    this.scene.add(this.worst);
  }

  focus(points) {
    if (!this.ok || !points || !points.length) return;
    const c = new THREE.Vector3();
    points.forEach((p) => c.add(new THREE.Vector3(...p)));
    c.multiplyScalar(1 / points.length);
    this.controls.target.copy(c);
    this.controls.update();
    this.changed();
  }
}
