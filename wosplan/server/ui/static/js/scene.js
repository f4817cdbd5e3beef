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

// Rendering is on demand and capped. Robot poses and paths only mark the scene dirty: the page
// renders it in its own frame (app.js, a few per second while robots move), together with the text
// and plots, so one compositor frame carries all. Camera moves and loads render here, at most
// MAX_FPS. Nothing is drawn while hidden. No antialiasing and no preserved drawing buffer: each
// costs a resolve or a copy per frame.
//
// Software WebGL (SwiftShader, llvmpipe: a headless or GPU-less browser) spends its time on
// triangles: the URDFs' visual meshes are ~240k, 7k-30k a link, about 0.1 s of a core per frame.
// There, links with a collision mesh show it instead (a few hundred triangles, tinted with the
// robot's colour) and the canvas is drawn at half its size in each direction (SwiftShader runs
// its fragment work on every core at once: a quarter of the pixels keeps each frame's burst
// short). The page's "detailed meshes" box switches to the visual meshes at full size, the
// default with a GPU.
const MAX_FPS = 20;
// [rad, m] a pose change below this is not drawn: an idle arm's state repeats its pose up to
// simulation noise (1e-10 m of finger width, 1e-55 rad), which would otherwise redraw the scene
// at the page's frame rate forever; 1e-6 rad moves a point a metre out by a micrometre.
const POSE_EPS = 1e-6;
const SOFTWARE = /swiftshader|llvmpipe|softpipe|software|basic render/i;

export const COLOURS = ['#2f6fde', '#e07b00', '#2e9d5b', '#b03aa8', '#c62828', '#00838f'];

export class Scene {
  constructor(canvas) {
    this.canvas = canvas;
    this.renderer = new THREE.WebGLRenderer({ canvas, antialias: false });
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
    this.renders = 0; // drawn so far (for tests and the curious)
    this.lastRender = -Infinity;
    this.materials = [];
    const gl = this.renderer.getContext();
    const info = gl.getExtension('WEBGL_debug_renderer_info');
    this.rendererName = String(gl.getParameter(info ? info.UNMASKED_RENDERER_WEBGL : gl.RENDERER));
    this.software = SOFTWARE.test(this.rendererName);
    this.detailed = !this.software;
    new ResizeObserver(() => this.resize()).observe(canvas);
    document.addEventListener('visibilitychange', () => { if (this.dirty) this._schedule(); });
    this.resize();
  }

  // Ask for one frame; bursts of changes within 1/MAX_FPS share it.
  invalidate() {
    this.dirty = true;
    this._schedule();
  }

  // Inside an animation frame: draw now if anything changed.
  update(now = performance.now()) {
    if (!this.dirty || document.hidden) return;
    this.dirty = false;
    this.lastRender = now;
    for (const rec of this.robots.values()) if (rec.pathDirty) this._buildPath(rec);
    this.renderer.render(this.scene, this.camera);
    this.renders++;
    this.drawn = { calls: this.renderer.info.render.calls, triangles: this.renderer.info.render.triangles };
  }

  _schedule() {
    if (this.pending || document.hidden) return;
    this.pending = true;
    const wait = Math.max(0, this.lastRender + 1000 / MAX_FPS - performance.now());
    setTimeout(() => requestAnimationFrame(now => {
      this.pending = false;
      this.update(now);
    }), wait);
  }

  // Visual meshes (true) or, where a link has one, its collision mesh (false).
  setDetailed(detailed) {
    this.detailed = detailed;
    for (const rec of this.robots.values()) this._showMeshes(rec);
    this.resize();
  }

  _showMeshes(rec) {
    for (const { visual, collision } of rec.swaps) {
      for (const v of visual) v.visible = this.detailed;
      for (const c of collision) c.visible = !this.detailed;
    }
  }

  resize() {
    const w = this.canvas.clientWidth || 640, h = this.canvas.clientHeight || 400;
    const k = this.detailed ? 1 : 0.5;
    this.renderer.setSize(Math.round(k * w), Math.round(k * h), false); // CSS keeps the canvas size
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
      loader.parseCollision = true; // both forms are loaded: switching is then free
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
      const rec = { entry, base, path, pathDirty: false, robot: null, trail: [], motionId: null, q: null, fingers: 0, swaps: [] };
      this.robots.set(entry.id, rec);
      let failed = null;
      manager.onError = url => { failed = failed || url; };
      manager.onLoad = () => {
        if (rec.robot) this._pairMeshes(rec, colour);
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

  // Per link: its visual groups drawn from a mesh file and its collision groups, if it has a
  // collision mesh; other links keep their visual (primitives are cheap) and hide the collision.
  _pairMeshes(rec, colour) {
    const tint = new THREE.MeshPhongMaterial({ color: new THREE.Color(colour).lerp(new THREE.Color('#ffffff'), 0.55) });
    const fromMesh = g => !!g.urdfNode && !!g.urdfNode.querySelector('mesh');
    for (const link of Object.values(rec.robot.links)) {
      const visual = link.children.filter(c => c.isURDFVisual);
      const collision = link.children.filter(c => c.isURDFCollider);
      // flat normals: some exported STL files carry zero normals (drawn black otherwise)
      for (const c of collision) c.traverse(o => { if (o.isMesh) { o.material = tint; o.geometry.computeVertexNormals(); } });
      if (visual.some(fromMesh) && collision.some(fromMesh)) rec.swaps.push({ visual, collision });
      else for (const c of collision) c.visible = false;
    }
    this._showMeshes(rec);
  }

  // Whether this pose differs from the one drawn by more than POSE_EPS (an unknown robot: no).
  moved(id, q, fingerWidth) {
    const rec = this.robots.get(id);
    if (!rec) return false;
    if (!rec.q || rec.q.length !== q.length) return true;
    return Math.abs((fingerWidth || 0) - (rec.fingers || 0)) > POSE_EPS || q.some((v, i) => Math.abs(v - rec.q[i]) > POSE_EPS);
  }

  setJoints(id, q, fingerWidth, force = false) {
    const rec = this.robots.get(id);
    if (!rec) return;
    // An idle arm keeps sending the same pose at the state rate: nothing to draw then.
    if (!force && rec.robot && !this.moved(id, q, fingerWidth)) return;
    rec.q = q; rec.fingers = fingerWidth;
    if (!rec.robot) return;
    rec.entry.joint_names.forEach((name, i) => rec.robot.setJointValue(name, q[i]));
    for (const name of rec.entry.gripper_joints) rec.robot.setJointValue(name, (fingerWidth || 0) / 2);
    this.dirty = true; // drawn in the page's next frame
  }

  // Live trail: the TCP positions [base frame] of the running motion, restarted for each new one.
  addTrailPoint(id, motionId, pos) {
    const rec = this.robots.get(id);
    if (!rec) return false;
    if (motionId !== rec.motionId) { rec.motionId = motionId; rec.trail = []; }
    const last = rec.trail[rec.trail.length - 1];
    if (last && Math.hypot(pos[0] - last[0], pos[1] - last[1], pos[2] - last[2]) < 1e-5) return false;
    rec.trail.push(pos.slice(0, 3));
    this._setPath(rec);
    return true;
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
    this._setPath(rec);
    if (rec.q) this.setJoints(id, rec.q, rec.fingers, true);
  }

  // Every point is kept; the line is rebuilt once per drawn frame, not once per point.
  _setPath(rec) {
    rec.pathDirty = true;
    this.dirty = true;
  }

  _buildPath(rec) {
    rec.pathDirty = false;
    rec.path.visible = rec.trail.length >= 2;
    if (rec.path.visible) {
      const geom = new LineGeometry();
      geom.setPositions(rec.trail.flat());
      rec.path.geometry.dispose();
      rec.path.geometry = geom;
    }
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
