//! End-to-end object test against the synthetic world's ground truth: `nfslam sim --preset
//! kitti-like --seed 1` (300 frames, rendered once into `target/objects-cache/`), the
//! front-end with the sim's instance masks as detections, the tracker, and the object map.
//!
//! How it counts (per sequence):
//! - A ground-truth car is *seen* in a keyframe when its instance is among the keyframe's
//!   detections with a mask box at least 25 px tall (KITTI's smallest evaluated height) and its
//!   centre is within 25 m of the camera. A car seen in at least Q keyframes *qualifies*.
//!   `NFSLAM_RECALL=1` prints every seen observation that is not on its car's main object.
//!   `NFSLAM_FIT_TRACE=1` (fitted test) prints each fit's motion, costs and views.
//! - An object's ground-truth car is the majority car of its observations (from the
//!   detections' instance ids, which the object map itself never needs).
//! - Exactly one object: every qualifying car is the majority car of exactly one published
//!   object.
//! - Association precision: of all observations of published objects, the fraction whose car
//!   is the object's car. Recall: of all seen observations of qualifying cars, the fraction
//!   assigned to their car's main object (the one holding most of them).
//! - 3D IoU: per qualifying car, its main object's box against the ground-truth box, compared
//!   in the camera frame of the object's newest keyframe (estimated box through the estimated
//!   camera, ground truth through the true camera), so trajectory drift does not count.
//!
//! Run: `cargo test --release -p nfslam-objects --test sim_objects -- --ignored --nocapture`
//! (a debug build takes several minutes of tracking).

use std::collections::BTreeMap;
use std::path::PathBuf;

use nalgebra::Vector3;
use nfslam_eval::objects::OrientedBox;
use nfslam_geometry::Se3;
use nfslam_objects::box3d::Box3;
use nfslam_objects::worker::Worker;
use nfslam_objects::{ObjectMap, ObjectParams, ObjectState, ResultQueue};
use nfslam_shape::ShapeModel;
use nfslam_slam::sim_eval::{
    ensure_sequence, observation_from_features, read_observations, write_observations,
};
use nfslam_slam::{FrameObservation, Tracker, TrackerParams};
use nfslam_vision::detection::{Detection, read_mots_png};
use nfslam_vision::frontend::{Frontend, FrontendConfig};

const RANGE: f64 = 25.0;
const MIN_HEIGHT_PX: f32 = 25.0;

struct GtCar {
    pose: Se3,
    dims: Vector3<f64>,
}

struct Sequence {
    camera: nfslam_geometry::StereoCamera,
    obs: Vec<FrameObservation>,
    dets: Vec<Vec<Detection>>,
    gt: Vec<Se3>,
    cars: BTreeMap<u32, GtCar>,
}

fn cache_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../target/objects-cache")
}

fn load() -> Sequence {
    let dir = ensure_sequence("kitti-like", None, 1, &cache_dir(), |_, _| {}).expect("render");
    let seq = nfslam_kitti::OdometrySequence::open(&dir).expect("open");
    let dets: Vec<Vec<Detection>> = (0..seq.len)
        .map(|i| read_mots_png(&dir.join(format!("instance_0/{i:06}.png"))).expect("masks"))
        .collect();
    let cache = dir.join("observations-masks.bin");
    let obs = match read_observations(&cache) {
        Ok(o) if o.len() == seq.len => o,
        _ => {
            let mut fe = Frontend::new(FrontendConfig::default(), seq.camera).unwrap();
            let mut out = Vec::new();
            for (i, d) in dets.iter().enumerate() {
                let (l, r) = seq.load_stereo(i).unwrap();
                let f = fe.process(i as u64, &l, &r, d).unwrap();
                out.push(observation_from_features(
                    &f,
                    (seq.times[i] * 1e9).round() as u64,
                ));
            }
            write_observations(&cache, &out).unwrap();
            out
        }
    };
    // Keypoint instances are 1 + the index into the frame's detections (FrameFeatures v2); a
    // cache written by a front-end that tagged track ids is translated.
    let mut obs = obs;
    for (o, d) in obs.iter_mut().zip(&dets) {
        for k in o.keypoints.iter_mut() {
            if k.instance as usize > d.len() {
                k.instance = d
                    .iter()
                    .position(|x| x.track_id == k.instance)
                    .map_or(0, |i| i as u32 + 1);
            }
        }
    }
    let gt = nfslam_kitti::read_poses(&dir.join("poses.txt")).unwrap();
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("objects/cars.json")).unwrap())
            .unwrap();
    let mut cars = BTreeMap::new();
    for c in json.as_array().unwrap() {
        let id = c["id"].as_u64().unwrap() as u32;
        let m: Vec<f64> = c["t_world_object"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        let pose = nfslam_kitti::se3_from_row_major(&m.try_into().unwrap()).unwrap();
        let h: Vec<f64> = c["half_extents"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        cars.insert(
            id,
            GtCar {
                pose,
                dims: Vector3::new(2.0 * h[0], 2.0 * h[1], 2.0 * h[2]),
            },
        );
    }
    Sequence {
        camera: seq.camera,
        obs,
        dets,
        gt,
        cars,
    }
}

/// Ground-truth car of a detection (the sim's MOTS ids are `1000 * class + car id`).
fn gt_car(d: &Detection) -> u32 {
    d.track_id % 1000
}

/// A published object at the end of the run.
struct Estimate {
    /// Observations as (frame, ground-truth car).
    obs: Vec<(u64, u32)>,
    /// Its last 3D box initialisation (before its first fit).
    init_box: Option<Box3>,
    /// Its fitted box: the mesh's tight box placed by the node's pose (after the joint graph).
    fitted_box: Option<Box3>,
    /// Frame of its newest keyframe.
    frame: u64,
    /// That keyframe's estimated `T_cw`.
    t_cw: Se3,
}

struct Outcome {
    objects: BTreeMap<u64, Estimate>,
    keyframe_frames: Vec<u64>,
    /// Wall time of each `on_keyframe`, milliseconds (information only).
    keyframe_ms: Vec<f64>,
    /// Wall time of each fit, milliseconds (information only).
    fit_ms: Vec<f64>,
    /// Trajectory ATE against the ground truth, metres.
    ate: f64,
    stats: nfslam_objects::ObjectStats,
}

/// The tracker and the object map over the sequence; with `fit`, every job is fitted at once by
/// a [`Worker`] and its result applied in lockstep order (exactly the due results, before the
/// next frame; the rest at the end, as the mapper drains at end of data).
fn run(s: &Sequence, strip_track_ids: bool, fit: bool) -> Outcome {
    // The mapper's concurrent local mapping; NFSLAM_MAPPING_DELAY=0 compares the synchronous one.
    let mut tracking = TrackerParams::new(s.camera);
    if let Some(d) = std::env::var("NFSLAM_MAPPING_DELAY")
        .ok()
        .and_then(|v| v.parse().ok())
    {
        tracking.mapping_delay = d;
    }
    let mut tracker = Tracker::new(tracking);
    let mut objects = ObjectMap::new(ObjectParams::default());
    let mut worker =
        fit.then(|| Worker::new(ShapeModel::load(&ShapeModel::default_nf_path()).unwrap()));
    let mut queue = ResultQueue::new();
    let mut keyframe_frames = Vec::new();
    let (mut keyframe_ms, mut fit_ms) = (Vec::new(), Vec::new());
    let trace: Option<u32> = std::env::var("NFSLAM_TRACE_CAR")
        .ok()
        .and_then(|v| v.parse().ok());
    // Keyframes go to the object map once their local mapping is in (as the mapper does);
    // the last step is the tracker's finish.
    let mut waiting: BTreeMap<u64, usize> = BTreeMap::new();
    for step in 0..=s.obs.len() {
        for r in queue.take_ready(true, &objects.due()) {
            objects.apply_result(&mut tracker.map, &r).unwrap();
        }
        if let Some(o) = s.obs.get(step) {
            if let Some(kf) = tracker.track(o).unwrap().keyframe {
                keyframe_frames.push(step as u64);
                waiting.insert(kf, step);
            }
        } else {
            tracker.finish().unwrap();
        }
        for kf in tracker.take_mapped_keyframes() {
            let i = waiting.remove(&kf).expect("a made keyframe");
            let mut d = s.dets[i].clone();
            if strip_track_ids {
                d.iter_mut().for_each(|x| x.track_id = 0);
            }
            let t0 = std::time::Instant::now();
            let rep = objects
                .on_keyframe(&mut tracker.map, &s.camera, kf, &d)
                .unwrap();
            keyframe_ms.push(t0.elapsed().as_secs_f64() * 1e3);
            for (_, why) in &rep.invalid {
                eprintln!("invalid: {why}");
            }
            if let Some(car) = trace {
                trace_car(s, &objects, &tracker.map, kf, i, car, &d);
            }
            if !rep.merged.is_empty() || !rep.dropped.is_empty() {
                eprintln!(
                    "frame {i}: merged {:?} dropped {:?}",
                    rep.merged, rep.dropped
                );
            }
            if let Some(w) = worker.as_mut() {
                for job in &rep.jobs {
                    let t0 = std::time::Instant::now();
                    let r = w.run(job);
                    fit_ms.push(t0.elapsed().as_secs_f64() * 1e3);
                    if std::env::var_os("NFSLAM_FIT_TRACE").is_some() {
                        trace_fit(s, job, &r);
                    }
                    queue.push(r);
                }
            }
        }
        let _ = objects.take_updates(&tracker.map);
    }
    for r in queue.take_ready(false, &[]) {
        objects.apply_result(&mut tracker.map, &r).unwrap();
    }
    let map = &tracker.map;
    let mut out = BTreeMap::new();
    for (id, o) in objects.objects() {
        if o.state == ObjectState::Tentative {
            continue;
        }
        let obs: Vec<(u64, u32)> = o
            .observations
            .values()
            .map(|ob| (ob.frame_id, gt_car(&s.dets[ob.frame_id as usize][ob.index])))
            .collect();
        let Some((kf, newest)) = o
            .observations
            .iter()
            .rev()
            .find(|(k, _)| map.keyframes.contains_key(k))
        else {
            continue;
        };
        let fitted_box = o.fit.as_ref().and_then(|f| {
            let b = objects.current_box(*id, map)?;
            mesh_box(&f.mesh_vertices).map(|(offset, dims)| Box3 {
                center: b.center + b.rotation * offset,
                rotation: b.rotation,
                dimensions: dims,
            })
        });
        out.insert(
            *id,
            Estimate {
                obs,
                init_box: o.init_box,
                fitted_box,
                frame: newest.frame_id,
                t_cw: map.keyframes[kf].t_cw,
            },
        );
    }
    let traj = tracker.trajectory();
    let (est, gt): (Vec<Se3>, Vec<Se3>) = traj.iter().map(|(f, p)| (*p, s.gt[*f as usize])).unzip();
    let ate = nfslam_eval::ate(&est, &gt, false).map_or(f64::NAN, |a| a.rmse);
    Outcome {
        objects: out,
        keyframe_frames,
        keyframe_ms,
        fit_ms,
        ate,
        stats: objects.stats(),
    }
}

/// Centre offset and extents of a mesh's tight box (object frame).
fn mesh_box(v: &[[f32; 3]]) -> Option<(Vector3<f64>, Vector3<f64>)> {
    if v.is_empty() {
        return None;
    }
    let (mut lo, mut hi) = (
        Vector3::repeat(f64::INFINITY),
        Vector3::repeat(f64::NEG_INFINITY),
    );
    for p in v {
        let p = Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64);
        lo = lo.inf(&p);
        hi = hi.sup(&p);
    }
    Some((0.5 * (lo + hi), hi - lo))
}

struct Metrics {
    qualifying: usize,
    exactly_one: usize,
    missing: Vec<u32>,
    split: Vec<(u32, usize)>,
    precision: f64,
    recall: f64,
    /// 3D IoU of the initial boxes of the qualifying cars' main objects.
    ious_init: Vec<f64>,
    /// 3D IoU of the fitted boxes (main objects with a fit).
    ious_fit: Vec<f64>,
}

fn evaluate(s: &Sequence, out: &Outcome, q: usize) -> Metrics {
    // Seen observations of every car over the keyframes.
    let mut seen: BTreeMap<u32, Vec<u64>> = BTreeMap::new();
    for &f in &out.keyframe_frames {
        let c = s.gt[f as usize].translation.vector;
        for d in &s.dets[f as usize] {
            let car = gt_car(d);
            let Some(g) = s.cars.get(&car) else { continue };
            if d.bbox[3] - d.bbox[1] + 1.0 < MIN_HEIGHT_PX {
                continue;
            }
            if (g.pose.translation.vector - c).norm() > RANGE {
                continue;
            }
            seen.entry(car).or_default().push(f);
        }
    }
    let qualifying: Vec<u32> = seen
        .iter()
        .filter(|(_, v)| v.len() >= q)
        .map(|(c, _)| *c)
        .collect();
    // Majority car of each object.
    let majority: BTreeMap<u64, u32> = out
        .objects
        .iter()
        .map(|(id, e)| {
            let mut n: BTreeMap<u32, usize> = BTreeMap::new();
            for (_, c) in &e.obs {
                *n.entry(*c).or_default() += 1;
            }
            let best = n
                .iter()
                .max_by(|a, b| a.1.cmp(b.1).then(b.0.cmp(a.0)))
                .map(|x| *x.0)
                .unwrap();
            (*id, best)
        })
        .collect();
    let (mut good, mut total) = (0usize, 0usize);
    for (id, e) in &out.objects {
        for (_, c) in &e.obs {
            total += 1;
            good += (*c == majority[id]) as usize;
        }
    }
    let precision = good as f64 / total.max(1) as f64;
    let (mut found, mut wanted) = (0usize, 0usize);
    let mut exactly_one = 0;
    let mut missing = Vec::new();
    let mut split = Vec::new();
    let (mut ious_init, mut ious_fit) = (Vec::new(), Vec::new());
    for car in &qualifying {
        let objs: Vec<u64> = majority
            .iter()
            .filter(|(_, c)| *c == car)
            .map(|(o, _)| *o)
            .collect();
        match objs.len() {
            0 => missing.push(*car),
            1 => exactly_one += 1,
            n => split.push((*car, n)),
        }
        // Main object: the one holding most seen observations of the car.
        let frames = &seen[car];
        let holds = |o: u64| {
            out.objects[&o]
                .obs
                .iter()
                .filter(|(f, c)| c == car && frames.contains(f))
                .count()
        };
        let main = out
            .objects
            .keys()
            .copied()
            .max_by(|a, b| holds(*a).cmp(&holds(*b)).then(b.cmp(a)));
        if std::env::var_os("NFSLAM_RECALL").is_some() {
            // Why each seen observation is not on the main object.
            for &f in frames {
                let held = main
                    .is_some_and(|m| out.objects[&m].obs.iter().any(|(g, c)| *g == f && c == car));
                if held {
                    continue;
                }
                let other: Vec<u64> = out
                    .objects
                    .iter()
                    .filter(|(_, e)| e.obs.iter().any(|(g, c)| *g == f && c == car))
                    .map(|(o, _)| *o)
                    .collect();
                let det = s.dets[f as usize]
                    .iter()
                    .position(|d| gt_car(d) == *car)
                    .unwrap();
                let kps: Vec<_> = s.obs[f as usize]
                    .keypoints
                    .iter()
                    .filter(|k| k.instance as usize == det + 1)
                    .collect();
                let stereo = kps.iter().filter(|k| k.depth > 0.0).count();
                let d = &s.dets[f as usize][det];
                let dist = (s.cars[car].pose.translation.vector
                    - s.gt[f as usize].translation.vector)
                    .norm();
                let first = main.and_then(|m| out.objects[&m].obs.iter().map(|x| x.0).min());
                // Mask area over the area of the true box's image rectangle: how visible it is.
                let g = &s.cars[car];
                let gb = Box3 {
                    center: g.pose.translation.vector,
                    rotation: g.pose.rotation,
                    dimensions: g.dims,
                };
                let t_cw = s.gt[f as usize].inverse();
                let visible = nfslam_objects::box3d::project_box(&gb, &t_cw, &s.camera).map(|r| {
                    let (w, h) = (s.camera.width as f64 - 1.0, s.camera.height as f64 - 1.0);
                    let area = (r[2].min(w) - r[0].max(0.0)).max(0.0)
                        * (r[3].min(h) - r[1].max(0.0)).max(0.0);
                    d.mask
                        .as_ref()
                        .map_or(0.0, |m| m.area() as f64 / area.max(1.0))
                });
                eprintln!(
                    "miss car {car} frame {f}: h {:.0} px, {dist:.1} m, mask/box {visible:.2?}, keypoints {} stereo {stereo}, held by {other:?}, main {main:?} first obs {first:?}",
                    d.bbox[3] - d.bbox[1] + 1.0,
                    kps.len()
                );
            }
        }
        wanted += frames.len();
        if let Some(m) = main {
            found += holds(m);
            if holds(m) > 0 {
                let e = &out.objects[&m];
                let g = &s.cars[car];
                let truth = OrientedBox::from_rotation(
                    g.pose.translation.vector,
                    g.pose.rotation.to_rotation_matrix().matrix(),
                    [g.dims.x, g.dims.y, g.dims.z],
                );
                // The estimated box in its keyframe's camera, then through the true camera.
                let to_gt_world = s.gt[e.frame as usize] * e.t_cw;
                let iou = |b: &Box3| {
                    let c = (to_gt_world * nalgebra::Point3::from(b.center)).coords;
                    let r = (to_gt_world.rotation * b.rotation).to_rotation_matrix();
                    let d = b.dimensions;
                    OrientedBox::from_rotation(c, r.matrix(), [d.x, d.y, d.z]).iou(&truth)
                };
                ious_init.push(e.init_box.as_ref().map_or(0.0, iou));
                if let Some(b) = &e.fitted_box {
                    ious_fit.push(iou(b));
                }
                if std::env::var_os("NFSLAM_BOX_ERRORS").is_some() {
                    // Centre error (m), dimensions, yaw error (rad) of each box.
                    let err = |b: &Box3| {
                        let c = (to_gt_world * nalgebra::Point3::from(b.center)).coords;
                        let x = to_gt_world.rotation * b.rotation * Vector3::x();
                        let xt = g.pose.rotation * Vector3::x();
                        let yaw = (x.z.atan2(x.x) - xt.z.atan2(xt.x) + std::f64::consts::PI)
                            .rem_euclid(std::f64::consts::TAU)
                            - std::f64::consts::PI;
                        format!(
                            "centre {:.2} m, dims {:.2?}, yaw {:+.2}",
                            (c - g.pose.translation.vector).norm(),
                            b.dimensions.as_slice(),
                            yaw
                        )
                    };
                    eprintln!(
                        "car {car} (object {m}, dims {:.2?}) IoU {:.3} / {:.3}: init {} | fitted {}",
                        g.dims.as_slice(),
                        e.init_box.as_ref().map_or(0.0, iou),
                        e.fitted_box.as_ref().map_or(0.0, iou),
                        e.init_box.as_ref().map_or("-".into(), err),
                        e.fitted_box.as_ref().map_or("-".into(), err)
                    );
                }
            }
        }
    }
    Metrics {
        qualifying: qualifying.len(),
        exactly_one,
        missing,
        split,
        precision,
        recall: found as f64 / wanted.max(1) as f64,
        ious_init,
        ious_fit,
    }
}

/// Diagnostics of one fit (`NFSLAM_FIT_TRACE=1`): how far the fit moved the object, its costs,
/// and per view the box, the mask's fill of it, the depths, the cars in the view, and the
/// nearer cars whose detection boxes overlap it.
fn trace_fit(
    s: &Sequence,
    job: &nfslam_objects::messages::ShapeJob,
    r: &nfslam_objects::messages::ShapeResult,
) {
    let t0 = job.init_pose.isometry.translation.vector;
    let t1 = r.pose.isometry.translation.vector;
    let yaw = |q: &nalgebra::UnitQuaternion<f64>| {
        let x = q * Vector3::x();
        x.z.atan2(x.x)
    };
    eprintln!(
        "fit object {} rev {}: {:?} moved {:.2} m ({:+.2} {:+.2} {:+.2}), yaw {:+.2}, scale {:.2} -> {:.2}, dims {:.2?} -> {:.2?}, cost {:.3} -> {:.3} (surface {:.3} mask {:.3} depth {:.3} prior {:.3}), {} points, {} iterations",
        job.object_id,
        job.revision,
        r.status,
        (t1 - t0).norm(),
        (t1 - t0).x,
        (t1 - t0).y,
        (t1 - t0).z,
        yaw(&r.pose.isometry.rotation) - yaw(&job.init_pose.isometry.rotation),
        job.init_pose.scaling(),
        r.pose.scaling(),
        job.dimensions.as_slice(),
        r.dimensions.as_slice(),
        r.initial_cost,
        r.final_cost,
        r.cost_surface,
        r.cost_mask,
        r.cost_depth,
        r.cost_prior,
        job.points.len(),
        r.iterations
    );
    for v in &job.views {
        let f = v.frame_id as usize;
        let b = v.bbox;
        let area = ((b[2] - b[0] + 1.0) * (b[3] - b[1] + 1.0)) as f64;
        let fill = v.mask.as_ref().map_or(0.0, |m| m.area() as f64 / area);
        let hidden = v.occluders.as_ref().map_or(0.0, |m| {
            let (x0, y0) = (b[0].max(0.0) as i64, b[1].max(0.0) as i64);
            let n = (y0..=b[3] as i64)
                .flat_map(|y| (x0..=b[2] as i64).map(move |x| (x, y)))
                .filter(|&(x, y)| m.contains(x, y))
                .count();
            n as f64 / area
        });
        let dets = &s.dets[f];
        let cam = s.gt[f].translation.vector;
        let me = dets.iter().find(|d| d.bbox == b).map(gt_car);
        let dist = |c: u32| {
            s.cars
                .get(&c)
                .map_or(f64::NAN, |g| (g.pose.translation.vector - cam).norm())
        };
        let mine = me.map_or(f64::NAN, dist);
        let nearer: Vec<(u32, f32)> = dets
            .iter()
            .filter(|d| {
                d.bbox[2] > b[0] && d.bbox[0] < b[2] && d.bbox[3] > b[1] && d.bbox[1] < b[3]
            })
            .map(gt_car)
            .filter(|&c| Some(c) != me && dist(c) < mine)
            .map(|c| (c, dist(c) as f32))
            .collect();
        eprintln!(
            "    view frame {f}: car {me:?} at {mine:.1} m, box {b:?}, mask fill {fill:.2}, hidden {hidden:.2}, {} depths, nearer overlapping {nearer:?}",
            v.depths.len()
        );
    }
}

/// Diagnostics of one car at one keyframe (`NFSLAM_TRACE_CAR=id`).
fn trace_car(
    s: &Sequence,
    objects: &ObjectMap,
    map: &nfslam_slam::Map,
    kf: u64,
    frame: usize,
    car: u32,
    dets: &[Detection],
) {
    let Some(idx) = s.dets[frame].iter().position(|d| gt_car(d) == car) else {
        return;
    };
    let segs =
        nfslam_objects::segment::segment_keyframe(map, kf, &s.camera, dets, &Default::default());
    let seg = segs.iter().find(|x| x.index == idx);
    for x in &segs {
        eprintln!(
            "    instance {} (car {}) box {:?} median depth {:?} n {}",
            x.index,
            gt_car(&s.dets[frame][x.index]),
            x.bbox,
            x.median_depth.map(|v| v as f32),
            x.positions.len()
        );
    }
    let holder = objects
        .objects()
        .iter()
        .find(|(_, o)| o.observations.get(&kf).is_some_and(|ob| ob.index == idx));
    let c = s.gt[frame].translation.vector;
    let g = &s.cars[&car];
    let est_c = seg.and_then(|x| x.centroid);
    eprintln!(
        "trace car {car} frame {frame} kf {kf}: dist {:.1} m, kps {}, points {}, positions {}, centroid {:?}, object {:?}",
        (g.pose.translation.vector - c).norm(),
        seg.map_or(0, |x| x.keypoints.len()),
        seg.map_or(0, |x| x.points.len()),
        seg.map_or(0, |x| x.positions.len()),
        est_c.map(|v| [v.x as f32, v.y as f32, v.z as f32]),
        holder.map(|(id, o)| (
            *id,
            o.state,
            o.points.len(),
            o.observations.len(),
            objects.current_box(*id, map).map(|b| {
                let v = b.center;
                [v.x as f32, v.y as f32, v.z as f32]
            })
        )),
    );
    let gc = g.pose.translation.vector;
    let zc = (s.gt[frame].inverse() * nalgebra::Point3::from(gc)).z;
    let d = &s.dets[frame][idx];
    eprintln!(
        "    gt centre {:?}, gt depth {zc:.1}, median depth {:?}, box {:?}, depths of kps {:?}",
        [gc.x as f32, gc.y as f32, gc.z as f32],
        seg.and_then(|x| x.median_depth),
        d.bbox,
        seg.map(|x| {
            let k = &map.keyframes[&kf];
            let mut v: Vec<i32> = x
                .keypoints
                .iter()
                .filter(|&&i| k.keypoints[i].has_depth())
                .map(|&i| k.keypoints[i].depth.round() as i32)
                .collect();
            v.sort();
            v
        })
    );
}

/// Which objects hold observations of a car, and in which frames it was detected.
fn describe(s: &Sequence, out: &Outcome, car: u32) -> String {
    let mut t = String::new();
    for &f in &out.keyframe_frames {
        if let Some(d) = s.dets[f as usize].iter().find(|d| gt_car(d) == car) {
            let c = s.gt[f as usize].translation.vector;
            let dist = (s.cars[&car].pose.translation.vector - c).norm();
            t += &format!(
                " kf@{f}(h {:.0} px, {dist:.1} m)",
                d.bbox[3] - d.bbox[1] + 1.0
            );
        }
    }
    for (id, e) in &out.objects {
        let mine: Vec<u64> = e.obs.iter().filter(|x| x.1 == car).map(|x| x.0).collect();
        if !mine.is_empty() {
            let others: Vec<(u64, u32)> = e.obs.iter().filter(|x| x.1 != car).copied().collect();
            t += &format!(
                "; object {id} holds frames {mine:?} of {} (others: (frame, car) {others:?})",
                e.obs.len()
            );
        }
    }
    t
}

fn median(v: &[f64]) -> f64 {
    let mut v = v.to_vec();
    v.sort_by(f64::total_cmp);
    if v.is_empty() { 0.0 } else { v[v.len() / 2] }
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len().max(1) as f64
}

fn percentile(v: &[f64], q: f64) -> f64 {
    let mut v = v.to_vec();
    v.sort_by(f64::total_cmp);
    if v.is_empty() {
        0.0
    } else {
        v[((v.len() - 1) as f64 * q).round() as usize]
    }
}

fn report(s: &Sequence, label: &str, out: &Outcome, m: &Metrics) {
    eprintln!(
        "{label}: {} published objects; {} qualifying cars, {} exactly one, missing {:?}, split {:?}; \
         association precision {:.3} recall {:.3}; 3D IoU median initial {:.3} over {} (min {:.3}, mean {:.3}), \
         fitted {:.3} over {} (mean {:.3}); ATE {:.3} m; on_keyframe median {:.2} ms p90 {:.2} ms; fit median {:.1} ms p90 {:.1} ms; {:?}",
        out.objects.len(),
        m.qualifying,
        m.exactly_one,
        m.missing,
        m.split,
        m.precision,
        m.recall,
        median(&m.ious_init),
        m.ious_init.len(),
        m.ious_init.iter().copied().fold(f64::INFINITY, f64::min),
        mean(&m.ious_init),
        median(&m.ious_fit),
        m.ious_fit.len(),
        mean(&m.ious_fit),
        out.ate,
        percentile(&out.keyframe_ms, 0.5),
        percentile(&out.keyframe_ms, 0.9),
        percentile(&out.fit_ms, 0.5),
        percentile(&out.fit_ms, 0.9),
        out.stats,
    );
    for car in m.missing.iter().chain(m.split.iter().map(|x| &x.0)) {
        eprintln!("car {car}: {}", describe(s, out, *car));
    }
}

fn check_association(m: &Metrics) {
    assert!(m.qualifying >= 10, "the sequence has cars to find");
    assert_eq!(
        m.exactly_one, m.qualifying,
        "missing {:?}, split {:?}",
        m.missing, m.split
    );
    assert!(m.precision >= 0.95, "precision {}", m.precision);
    assert!(m.recall >= 0.95, "recall {}", m.recall);
    assert!(
        median(&m.ious_init) >= 0.5,
        "initial IoU median {}",
        median(&m.ious_init)
    );
}

/// Association and initial boxes, with and without detector track ids.
#[test]
#[ignore = "renders and tracks 300 frames: run with --release -- --ignored"]
fn kitti_like_seed1_objects_match_the_ground_truth() {
    let s = load();
    let q = ObjectParams::default().q;
    for strip in [false, true] {
        let out = run(&s, strip, false);
        let m = evaluate(&s, &out, q);
        report(
            &s,
            if strip {
                "track ids stripped"
            } else {
                "track ids kept"
            },
            &out,
            &m,
        );
        check_association(&m);
    }
}

/// The whole pipeline with shape fits applied in lockstep: association as above, and the
/// fitted boxes against the ground truth.
#[test]
#[ignore = "renders, tracks and fits 300 frames: run with --release -- --ignored"]
fn kitti_like_seed1_fitted_objects_match_the_ground_truth() {
    let s = load();
    let q = ObjectParams::default().q;
    let out = run(&s, false, true);
    let m = evaluate(&s, &out, q);
    report(&s, "fitted", &out, &m);
    check_association(&m);
    assert_eq!(
        m.ious_fit.len(),
        m.qualifying,
        "every qualifying car has a fit"
    );
    assert!(
        median(&m.ious_fit) >= 0.7,
        "fitted IoU median {}",
        median(&m.ious_fit)
    );
}

/// One captured box initialisation: its inputs, the estimated `T_cw` and frame of the
/// object's newest keyframe then, and the object's majority car at the end of the run.
struct InitCase {
    object: u64,
    frame: u64,
    t_cw: Se3,
    car: u32,
    inputs: nfslam_objects::init::InitInputs,
}

fn se3_line(t: &Se3) -> String {
    let v = t.translation.vector;
    let q = t.rotation.coords;
    format!("{} {} {} {} {} {} {}", v.x, v.y, v.z, q.x, q.y, q.z, q.w)
}

fn se3_parse(v: &[f64]) -> Se3 {
    Se3::from_parts(
        nalgebra::Translation3::new(v[0], v[1], v[2]),
        nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
            v[6], v[3], v[4], v[5],
        )),
    )
}

/// The space-separated numbers of a line of the cache.
fn floats(line: &str) -> Vec<f64> {
    line.split(' ').map(|x| x.parse().unwrap()).collect()
}

/// Every box initialisation of the no-fit run (track ids kept), cached as text in the
/// sequence cache (`init-inputs.txt`; delete it after changing the object map's inputs).
fn init_cases(s: &Sequence) -> Vec<InitCase> {
    use nfslam_objects::init::{BoxView, ClassPrior, InitInputs};
    let path = cache_dir().join("init-inputs.txt");
    if let Ok(text) = std::fs::read_to_string(&path) {
        let mut out = Vec::new();
        let mut lines = text.lines();
        while let Some(h) = lines.next() {
            let n = floats(h);
            let (np, nv) = (n[3] as usize, n[4] as usize);
            let t_cw = se3_parse(&n[5..12]);
            let g = floats(lines.next().unwrap());
            let mut points = Vec::new();
            for _ in 0..np {
                let p = floats(lines.next().unwrap());
                points.push(Vector3::new(p[0], p[1], p[2]));
            }
            let mut views = Vec::new();
            for _ in 0..nv {
                let p = floats(lines.next().unwrap());
                views.push(BoxView {
                    t_cw: se3_parse(&p[0..7]),
                    camera: s.camera,
                    bbox: [p[7], p[8], p[9], p[10]],
                    edges: [p[11] > 0.5, p[12] > 0.5, p[13] > 0.5, p[14] > 0.5],
                });
            }
            out.push(InitCase {
                object: n[0] as u64,
                frame: n[1] as u64,
                car: n[2] as u32,
                t_cw,
                inputs: InitInputs {
                    points,
                    views,
                    ground: nfslam_objects::ground::Plane {
                        down: Vector3::new(g[0], g[1], g[2]),
                        offset: g[3],
                    },
                    prior: ClassPrior::car(),
                    heading_hint: Vector3::new(g[4], g[5], g[6]),
                },
            });
        }
        return out;
    }
    let mut tracker = Tracker::new(TrackerParams::new(s.camera));
    let mut objects = ObjectMap::new(ObjectParams::default());
    objects.capture_init_inputs(true);
    let mut waiting: BTreeMap<u64, usize> = BTreeMap::new();
    let mut raw = Vec::new();
    for step in 0..=s.obs.len() {
        if let Some(o) = s.obs.get(step) {
            if let Some(kf) = tracker.track(o).unwrap().keyframe {
                waiting.insert(kf, step);
            }
        } else {
            tracker.finish().unwrap();
        }
        for kf in tracker.take_mapped_keyframes() {
            let i = waiting.remove(&kf).unwrap();
            objects
                .on_keyframe(&mut tracker.map, &s.camera, kf, &s.dets[i])
                .unwrap();
            for (id, newest, inp) in objects.take_init_inputs() {
                let k = &tracker.map.keyframes[&newest];
                raw.push((id, k.frame_id, k.t_cw, inp));
            }
        }
        let _ = objects.take_updates(&tracker.map);
    }
    // Majority car per object over its observations at the end.
    let mut car_of: BTreeMap<u64, u32> = BTreeMap::new();
    for (id, o) in objects.objects() {
        let mut n: BTreeMap<u32, usize> = BTreeMap::new();
        for ob in o.observations.values() {
            *n.entry(gt_car(&s.dets[ob.frame_id as usize][ob.index]))
                .or_default() += 1;
        }
        if let Some(c) = n.iter().max_by(|a, b| a.1.cmp(b.1).then(b.0.cmp(a.0))) {
            car_of.insert(*id, *c.0);
        }
    }
    let mut text = String::new();
    let mut out = Vec::new();
    for (id, frame, t_cw, inp) in raw {
        let Some(&car) = car_of.get(&id) else {
            continue;
        };
        text += &format!(
            "{id} {frame} {car} {} {} {}\n",
            inp.points.len(),
            inp.views.len(),
            se3_line(&t_cw)
        );
        let (g, h) = (&inp.ground, &inp.heading_hint);
        text += &format!(
            "{} {} {} {} {} {} {}\n",
            g.down.x, g.down.y, g.down.z, g.offset, h.x, h.y, h.z
        );
        for p in &inp.points {
            text += &format!("{} {} {}\n", p.x, p.y, p.z);
        }
        for v in &inp.views {
            let e = v.edges.map(|b| b as u8);
            text += &format!(
                "{} {} {} {} {} {} {} {} {}\n",
                se3_line(&v.t_cw),
                v.bbox[0],
                v.bbox[1],
                v.bbox[2],
                v.bbox[3],
                e[0],
                e[1],
                e[2],
                e[3]
            );
        }
        out.push(InitCase {
            object: id,
            frame,
            t_cw,
            car,
            inputs: inp,
        });
    }
    std::fs::write(&path, text).unwrap();
    out
}

/// Offline evaluation of the 3D box initialisation on every initialisation of the no-fit run
/// (`init-inputs.txt`): 3D IoU and centre errors (along the newest camera's viewing ray and
/// across it) of each object's first and last initial box, in the newest keyframe's camera
/// frame as [`evaluate`] compares them.
#[test]
#[ignore = "renders and tracks 300 frames (once): run with --release -- --ignored"]
fn kitti_like_seed1_box_initialisation_offline() {
    let s = load();
    let cases = init_cases(&s);
    // NFSLAM_INIT_PARAMS="sigma_point=0.2,sigma_surface=0.3;..." evaluates variants too.
    let mut variants = vec![nfslam_objects::init::InitParams::default()];
    for v in std::env::var("NFSLAM_INIT_PARAMS")
        .unwrap_or_default()
        .split(';')
    {
        if v.is_empty() {
            continue;
        }
        let mut p = nfslam_objects::init::InitParams::default();
        for kv in v.split(',') {
            let (k, x) = kv.split_once('=').unwrap();
            let x: f64 = x.parse().unwrap();
            match k {
                "sigma_point" => p.sigma_point = x,
                "sigma_surface" => p.sigma_surface = x,
                "face_reach" => p.face_reach = x,
                "sigma_px" => p.sigma_px = x,
                "yaw_prior_deg" => p.yaw_prior_deg = x,
                other => panic!("unknown parameter {other}"),
            }
        }
        variants.push(p);
    }
    for params in &variants {
        eprintln!("{params:?}");
        offline_report(&s, &cases, params);
    }
}

fn offline_report(s: &Sequence, cases: &[InitCase], params: &nfslam_objects::init::InitParams) {
    struct Row {
        object: u64,
        iou: f64,
        along: f64,
        across: f64,
        vertical: f64,
        yaw_deg: f64,
        facing: bool,
        dims: Vector3<f64>,
    }
    let mut rows = Vec::new();
    for c in cases {
        let Some(g) = s.cars.get(&c.car) else {
            continue;
        };
        let Ok(r) = c.inputs.run(params) else {
            rows.push(Row {
                object: c.object,
                iou: 0.0,
                along: f64::NAN,
                across: f64::NAN,
                vertical: f64::NAN,
                yaw_deg: f64::NAN,
                facing: false,
                dims: Vector3::zeros(),
            });
            continue;
        };
        let b = r.bbox;
        let to_gt_world = s.gt[c.frame as usize] * c.t_cw;
        let ctr = (to_gt_world * nalgebra::Point3::from(b.center)).coords;
        let rot = to_gt_world.rotation * b.rotation;
        let truth = OrientedBox::from_rotation(
            g.pose.translation.vector,
            g.pose.rotation.to_rotation_matrix().matrix(),
            [g.dims.x, g.dims.y, g.dims.z],
        );
        let d = b.dimensions;
        let iou =
            OrientedBox::from_rotation(ctr, rot.to_rotation_matrix().matrix(), [d.x, d.y, d.z])
                .iou(&truth);
        let cam = s.gt[c.frame as usize].translation.vector;
        let tc = g.pose.translation.vector;
        let mut ray = tc - cam;
        ray.y = 0.0;
        let ray = ray.normalize();
        let e = ctr - tc;
        let along = e.x * ray.x + e.z * ray.z;
        let across = (e.x * ray.z - e.z * ray.x).abs();
        let x = rot * Vector3::x();
        let xt = g.pose.rotation * Vector3::x();
        let yaw = (x.z.atan2(x.x) - xt.z.atan2(xt.x) + std::f64::consts::PI)
            .rem_euclid(std::f64::consts::TAU)
            - std::f64::consts::PI;
        let yaw_deg = yaw.abs().to_degrees();
        rows.push(Row {
            object: c.object,
            iou,
            along,
            across,
            vertical: e.y,
            yaw_deg: yaw_deg.min(180.0 - yaw_deg),
            facing: yaw_deg < 90.0,
            dims: d,
        });
    }
    let mut first: BTreeMap<u64, usize> = BTreeMap::new();
    let mut last: BTreeMap<u64, usize> = BTreeMap::new();
    for (i, r) in rows.iter().enumerate() {
        first.entry(r.object).or_insert(i);
        last.insert(r.object, i);
    }
    for (label, set) in [("first", &first), ("last", &last)] {
        let sel: Vec<&Row> = set.values().map(|&i| &rows[i]).collect();
        let f = |g: &dyn Fn(&Row) -> f64| -> Vec<f64> { sel.iter().map(|r| g(r)).collect() };
        let ious = f(&|r| r.iou);
        let mean = ious.iter().sum::<f64>() / ious.len().max(1) as f64;
        eprintln!(
            "{label} initial boxes ({}): IoU median {:.3} mean {:.3}; centre error along the ray median {:+.2} m (|.| {:.2}), across {:.2} m, vertical median {:+.2} m; yaw error (mod 180) median {:.1} deg, over 45 deg {}; facing right {} of {}; length median {:.2} width {:.2}",
            sel.len(),
            median(&ious),
            mean,
            median(&f(&|r| r.along)),
            median(&f(&|r| r.along.abs())),
            median(&f(&|r| r.across)),
            median(&f(&|r| r.vertical)),
            median(&f(&|r| r.yaw_deg)),
            sel.iter().filter(|r| r.yaw_deg > 45.0).count(),
            sel.iter().filter(|r| r.facing).count(),
            sel.len(),
            median(&f(&|r| r.dims.x)),
            median(&f(&|r| r.dims.z)),
        );
    }
    let all: Vec<f64> = rows.iter().map(|r| r.iou).collect();
    eprintln!(
        "all {} initialisations: IoU median {:.3} mean {:.3}",
        all.len(),
        median(&all),
        all.iter().sum::<f64>() / all.len().max(1) as f64
    );
}
