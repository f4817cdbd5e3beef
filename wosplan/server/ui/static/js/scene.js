// The 3D view: every robot of the cell from its URDF and meshes (served by the daemon), posed from
// the state topic, with the TCP path of its last motion. Z is up, as in the URDFs and the cell file.
import * as THREE from 'three';
import { OrbitControls } from 'three/examples/jsm/controls/OrbitControls.js';
import { STLLoader } from 'three/examples/jsm/loaders/STLLoader.js';
import { ColladaLoader } from 'three/examples/jsm/loaders/ColladaLoader.js';
import { Line2 } from 'three/examples/jsm/lines/Line2.js';
import { LineGeometry } from 'three/examples/jsm/lines/LineGeometry.js';
import { LineMaterial } from 'three/examples/jsm/lines/LineMaterial.js';
import URDFLoader from 'urdf-loader';

// Rendering is on demand (a new pose, path or camera move) and capped: software WebGL in a headless
// browser costs a core at 60 fps, and the state topic is 20 Hz anyway. Nothing is drawn while hidden.
const MAX_FPS = 10;

export const COLOURS = ['#2f6fde', '#e07b00', '#2e9d5b', '#b03aa8', '#c62828', '#00838f'];

export class Scene {
  constructor(canvas) {
    this.canvas = canvas;
    this.renderer = new THREE.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
    this.renderer.setPixelRatio(1);
    this.scene = new THREE.Scene();
    this.scene.background = new THREE.Color('#dfe4ec');
    this.camera = new THREE.PerspectiveCamera(40, 1, 0.05, 50);
    this.camera.up.set(0, 0, 1);
    this.camera.position.set(2.35, -0.55, 1.9);
    this.controls = new OrbitControls(this.camera, canvas);
    this.controls.target.set(0, 0, 0.15);
    this.controls.addEventListener('change', () => this.invalidate());
    this.controls.update();
    this.scene.add(new THREE.HemisphereLight('#ffffff', '#8090a0', 2.2));
    const sun = new THREE.DirectionalLight('#ffffff', 1.6);
    sun.position.set(2, 1.5, 4);
    this.scene.add(sun);
    const grid = new THREE.GridHelper(6, 24, '#9aa5b8', '#c3cad6');
    grid.rotation.x = Math.PI / 2; // GridHelper lies in XZ; the world floor is XY
    this.scene.add(grid);
    this.robots = new Map();
    this.dirty = false;
    this.pending = false;
    this.lastRender = -Infinity;
    this.materials = [];
    new ResizeObserver(() => this.resize()).observe(canvas);
    document.addEventListener('visibilitychange', () => { if (this.dirty) this._schedule(); });
    this.resize();
  }

  // Ask for one frame; bursts of changes within 1/MAX_FPS share it.
  invalidate() {
    this.dirty = true;
    this._schedule();
  }

  _schedule() {
    if (this.pending || document.hidden) return;
    this.pending = true;
    const wait = Math.max(0, this.lastRender + 1000 / MAX_FPS - performance.now());
    setTimeout(() => requestAnimationFrame(now => {
      this.pending = false;
      if (!this.dirty || document.hidden) return;
      this.dirty = false;
      this.lastRender = now;
      this.renderer.render(this.scene, this.camera);
    }), wait);
  }

  resize() {
    const w = this.canvas.clientWidth || 640, h = this.canvas.clientHeight || 400;
    this.renderer.setSize(w, h, false);
    this.camera.aspect = w / h;
    for (const m of this.materials) m.resolution.set(w, h);
    this.camera.updateProjectionMatrix();
    this.invalidate();
  }

  // Load one robot (URDF + meshes, each fetched with the auth headers); resolves once all are in.
  addRobot(entry, headers, colour) {
    return new Promise((resolve, reject) => {
      const manager = new THREE.LoadingManager();
      const loader = new URDFLoader(manager);
      loader.fetchOptions = { headers };
      loader.parseCollision = false;
      loader.loadMeshCb = (path, mgr, material, done) => loadMesh(path, mgr, material, headers, done);
      const base = new THREE.Group();
      const [x, y, z, roll, pitch, yaw] = entry.base_pose;
      base.position.set(x, y, z);
      base.rotation.set(roll, pitch, yaw, 'ZYX'); // R = Rz(yaw)·Ry(pitch)·Rx(roll), as the cell file
      this.scene.add(base);
      const pathMaterial = new LineMaterial({ color: colour, linewidth: 3, depthTest: false });
      pathMaterial.resolution.set(this.canvas.clientWidth || 640, this.canvas.clientHeight || 400);
      this.materials.push(pathMaterial);
      const path = new Line2(new LineGeometry(), pathMaterial);
      path.frustumCulled = false;
      path.renderOrder = 1; // drawn over the arm, so the path shows where the hand hides it
      path.visible = false;
      base.add(path);
      const rec = { entry, base, path, robot: null, trail: [], motionId: null, q: null, fingers: 0 };
      this.robots.set(entry.id, rec);
      let failed = null;
      manager.onError = url => { failed = failed || url; };
      manager.onLoad = () => {
        this.invalidate();
        if (failed) reject(new Error(`could not load ${failed}`));
        else resolve(rec);
      };
      loader.load(entry.urdf, robot => {
        rec.robot = robot;
        base.add(robot);
        if (rec.q) this.setJoints(entry.id, rec.q, rec.fingers, true);
      }, undefined, err => reject(err));
    });
  }

  setJoints(id, q, fingerWidth, force = false) {
    const rec = this.robots.get(id);
    if (!rec) return;
    // An idle arm keeps sending the same pose at the state rate: nothing to draw then.
    const same = !force && rec.robot && rec.q && rec.fingers === fingerWidth && rec.q.length === q.length && rec.q.every((v, i) => v === q[i]);
    rec.q = q; rec.fingers = fingerWidth;
    if (same) return;
    if (!rec.robot) return;
    rec.entry.joint_names.forEach((name, i) => rec.robot.setJointValue(name, q[i]));
    for (const name of rec.entry.gripper_joints) rec.robot.setJointValue(name, (fingerWidth || 0) / 2);
    this.invalidate();
  }

  // Live trail: the TCP positions [base frame] of the running motion, restarted for each new one.
  addTrailPoint(id, motionId, pos) {
    const rec = this.robots.get(id);
    if (!rec) return;
    if (motionId !== rec.motionId) { rec.motionId = motionId; rec.trail = []; }
    const last = rec.trail[rec.trail.length - 1];
    if (last && Math.hypot(pos[0] - last[0], pos[1] - last[1], pos[2] - last[2]) < 1e-5) return;
    rec.trail.push(pos.slice(0, 3));
    this._setPath(rec, rec.trail);
  }

  // The exact path of a finished motion: forward kinematics of the URDF over its q_ref rows.
  setPathFromJoints(id, motionId, rows) {
    const rec = this.robots.get(id);
    if (!rec || !rec.robot || !rows.length) return;
    const link = rec.robot.links[rec.entry.ee_link];
    if (!link) return;
    const off = rec.entry.ee_offset ? new THREE.Vector3(...rec.entry.ee_offset.slice(0, 3)) : new THREE.Vector3();
    const pts = [];
    for (const q of rows) {
      rec.entry.joint_names.forEach((name, i) => rec.robot.setJointValue(name, q[i]));
      rec.base.updateMatrixWorld(true);
      const p = link.localToWorld(off.clone());
      rec.base.worldToLocal(p);
      pts.push([p.x, p.y, p.z]);
    }
    rec.motionId = motionId;
    rec.trail = pts;
    this._setPath(rec, pts);
    if (rec.q) this.setJoints(id, rec.q, rec.fingers, true);
  }

  _setPath(rec, pts) {
    rec.path.visible = pts.length >= 2;
    if (rec.path.visible) {
      const geom = new LineGeometry();
      geom.setPositions(pts.flat());
      rec.path.geometry.dispose();
      rec.path.geometry = geom;
    }
    this.invalidate();
  }

  pathPoints(id) {
    const rec = this.robots.get(id);
    return rec ? rec.trail.map(p => p.slice()) : [];
  }
}

async function loadMesh(path, manager, material, headers, done) {
  manager.itemStart(path);
  try {
    const res = await fetch(path, { headers });
    if (!res.ok) throw new Error(`${path}: HTTP ${res.status}`);
    if (/\.stl$/i.test(path)) {
      const geom = new STLLoader().parse(await res.arrayBuffer());
      done(new THREE.Mesh(geom, material || new THREE.MeshPhongMaterial()));
    } else if (/\.dae$/i.test(path)) {
      const dae = new ColladaLoader().parse(await res.text(), THREE.LoaderUtils.extractUrlBase(path));
      done(dae.scene); // urdf-loader resets its rotation: the URDF link frame is the mesh's frame
    } else {
      throw new Error(`${path}: no loader for this mesh format`);
    }
  } catch (err) {
    manager.itemError(path);
    done(null, err);
  }
  manager.itemEnd(path);
}
