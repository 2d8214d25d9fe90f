//! Fast end-to-end object test against a synthetic ground truth, without rendering (CI): a
//! straight drive past parked cars through the tracker's synthetic street
//! (`nfslam_slam::synthetic`), the cars as box surfaces of points with their own descriptors,
//! the detector as the cars' projected box hulls (masks cut by nearer cars, keypoints behind a
//! nearer car hidden), the real tracker with concurrent local mapping, and the object map.
//!
//! How it counts: a car is *seen* in a keyframe when it is detected there with a box at least
//! 25 px tall and its centre within 25 m of the camera; a car seen in at least Q keyframes
//! *qualifies*. An object's car is the majority car of its observations. Association
//! precision: of all observations of published objects, the fraction of its car's; recall: of
//! the seen observations of qualifying cars, the fraction held by their car's main object (the
//! one holding most). Initial box: 3D IoU of the main object's last initialisation against the
//! true box, in the camera of the object's newest keyframe (estimated box through the estimated
//! camera, truth through the true camera). The slower rendered-world version is
//! `tests/sim_objects.rs`.
//!
//! The second test replaces the shape worker by an oracle that measures each job's object from
//! its newest view (the true relative pose, perturbed), applied in lockstep: every qualifying
//! car gets a fit, its camera-object factors go through local BA under concurrent local
//! mapping, and its node ends close to the truth.

use std::collections::BTreeMap;

use nalgebra::{Point3, UnitQuaternion, Vector3};
use nfslam_eval::objects::OrientedBox;
use nfslam_geometry::{Se3, Sim3, StereoCamera};
use nfslam_objects::box3d::{Box3, normalisation_scale};
use nfslam_objects::{
    FitStatus, ObjectMap, ObjectParams, ObjectState, ResultQueue, ShapeJob, ShapeResult,
};
use nfslam_slam::synthetic::{ObservationNoise, SyntheticWorld, observe, street_world};
use nfslam_slam::{FrameObservation, Tracker, TrackerParams};
use nfslam_vision::detection::Detection;
use nfslam_vision::rle::RleMask;

const RANGE: f64 = 25.0;
const MIN_HEIGHT_PX: f64 = 25.0;
const FRAMES: usize = 150;
const STEP: f64 = 0.6;

/// splitmix64: the test's own seeded generator.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }
    fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * (self.next() >> 11) as f64 / (1u64 << 53) as f64
    }
}

struct Street {
    cam: StereoCamera,
    /// True `T_world_camera` per frame.
    gt: Vec<Se3>,
    /// True boxes by car id.
    cars: BTreeMap<u32, Box3>,
    world: SyntheticWorld,
}

/// Parked cars on both sides of a straight street (centres 2.4 m left and right, 9-13 m apart,
/// headings within 0.15 rad of the street), their box surfaces sampled every ~0.3 m.
fn street(seed: u64) -> Street {
    let cam = StereoCamera::kitti_00();
    let gt: Vec<Se3> = (0..FRAMES)
        .map(|i| Se3::translation(0.0, 0.0, STEP * i as f64))
        .collect();
    let mut world = street_world(&gt, 60, seed);
    let mut rng = Rng(seed ^ 0xc0ffee);
    let mut cars = BTreeMap::new();
    for side in [-1.0, 1.0] {
        let mut z = rng.uniform(8.0, 14.0);
        while z < STEP * FRAMES as f64 + 10.0 {
            let dims = Vector3::new(
                rng.uniform(3.9, 4.8),
                rng.uniform(1.4, 1.6),
                rng.uniform(1.6, 1.9),
            );
            let yaw = rng.uniform(-0.15, 0.15);
            let forward = Vector3::new(yaw.sin(), 0.0, yaw.cos());
            let center = Vector3::new(side * 2.4, 1.65 - 0.5 * dims.y, z);
            let id = cars.len() as u32 + 1;
            cars.insert(
                id,
                Box3::from_axes(center, forward, Vector3::y(), dims).unwrap(),
            );
            z += rng.uniform(9.0, 13.0);
        }
    }
    // No street point inside a car; only the near structure (facades and road, within 11 m
    // of the street).
    let keep: Vec<bool> = world
        .points
        .iter()
        .map(|p| p.x.abs() <= 11.0 && cars.values().all(|b| !b.contains(p, 0.3)))
        .collect();
    let mut w = SyntheticWorld {
        points: Vec::new(),
        sizes: Vec::new(),
        descriptors: Vec::new(),
        angles: Vec::new(),
        responses: Vec::new(),
    };
    for (i, k) in keep.iter().enumerate() {
        if *k {
            w.points.push(world.points[i]);
            // Small structure (0.15-0.4 m: detected closer than 9-24 m), so that points
            // leave the view every few metres and keyframes come as in the rendered drive.
            w.sizes.push(0.15 + 0.25 * (world.sizes[i] - 0.2) / 1.3);
            w.descriptors.push(world.descriptors[i]);
            w.angles.push(world.angles[i]);
            w.responses.push(world.responses[i]);
        }
    }
    world = w;
    // Box surfaces (no bottom) in the object frame, about 0.3 m apart.
    for b in cars.values() {
        let h = b.half();
        let grid = |n: f64| ((2.0 * n / 0.3).round() as usize).max(2);
        let mut face = |axis: usize, sign: f64| {
            let (a, c) = ((axis + 1) % 3, (axis + 2) % 3);
            for i in 0..grid(h[a]) {
                for j in 0..grid(h[c]) {
                    let mut p = Vector3::zeros();
                    p[axis] = sign * h[axis];
                    p[a] =
                        -h[a] + 2.0 * h[a] * (i as f64 + rng.uniform(0.2, 0.8)) / grid(h[a]) as f64;
                    p[c] =
                        -h[c] + 2.0 * h[c] * (j as f64 + rng.uniform(0.2, 0.8)) / grid(h[c]) as f64;
                    let q = b.center + b.rotation * p;
                    world.points.push(q);
                    // Detected from about 2 m (0.12 m features) to 50 m (0.9 m).
                    world.sizes.push(rng.uniform(0.12, 0.9));
                    let mut d = [0u8; 32];
                    for chunk in d.chunks_mut(8) {
                        chunk.copy_from_slice(&rng.next().to_le_bytes());
                    }
                    world.descriptors.push(d);
                    world.angles.push(rng.uniform(0.0, 360.0) as f32);
                    world.responses.push(rng.uniform(0.2, 1.0) as f32);
                }
            }
        };
        // Object y points down: the roof is y = -h.y, the bottom is not seen.
        for axis in 0..3 {
            if axis != 1 {
                face(axis, 1.0);
            }
            face(axis, -1.0);
        }
    }
    Street {
        cam,
        gt,
        cars,
        world,
    }
}

/// Convex hull (counter-clockwise, monotone chain) of image points.
fn hull(mut p: Vec<[f64; 2]>) -> Vec<[f64; 2]> {
    p.sort_by(|a, b| a[0].total_cmp(&b[0]).then(a[1].total_cmp(&b[1])));
    let cross = |o: [f64; 2], a: [f64; 2], b: [f64; 2]| {
        (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])
    };
    let mut h: Vec<[f64; 2]> = Vec::new();
    for pass in 0..2 {
        let start = h.len();
        let iter: Box<dyn Iterator<Item = &[f64; 2]>> = if pass == 0 {
            Box::new(p.iter())
        } else {
            Box::new(p.iter().rev())
        };
        for &q in iter {
            while h.len() >= start + 2 && cross(h[h.len() - 2], h[h.len() - 1], q) <= 0.0 {
                h.pop();
            }
            h.push(q);
        }
        h.pop();
    }
    h
}

fn inside(h: &[[f64; 2]], x: f64, y: f64) -> bool {
    h.len() >= 3
        && (0..h.len()).all(|i| {
            let (a, b) = (h[i], h[(i + 1) % h.len()]);
            (b[0] - a[0]) * (y - a[1]) - (b[1] - a[1]) * (x - a[0]) >= 0.0
        })
}

/// A car in one frame: its hull, box, camera depth of its centre and farthest corner.
struct Visible {
    car: u32,
    hull: Vec<[f64; 2]>,
    bbox: [f64; 4],
    depth: f64,
    far: f64,
}

fn visible_cars(s: &Street, t_cw: &Se3) -> Vec<Visible> {
    let (w, h) = (s.cam.width as f64, s.cam.height as f64);
    let mut out: Vec<Visible> = s
        .cars
        .iter()
        .filter_map(|(&car, b)| {
            let corners: Vec<Vector3<f64>> = b
                .corners()
                .iter()
                .map(|c| (t_cw * Point3::from(*c)).coords)
                .collect();
            if corners.iter().any(|c| c.z < 0.5) {
                return None;
            }
            let px: Vec<[f64; 2]> = corners
                .iter()
                .map(|c| {
                    [
                        s.cam.fx * c.x / c.z + s.cam.cx,
                        s.cam.fy * c.y / c.z + s.cam.cy,
                    ]
                })
                .collect();
            let hl = hull(px);
            let bbox = [
                hl.iter()
                    .map(|p| p[0])
                    .fold(f64::INFINITY, f64::min)
                    .max(0.0),
                hl.iter()
                    .map(|p| p[1])
                    .fold(f64::INFINITY, f64::min)
                    .max(0.0),
                hl.iter()
                    .map(|p| p[0])
                    .fold(f64::NEG_INFINITY, f64::max)
                    .min(w - 1.0),
                hl.iter()
                    .map(|p| p[1])
                    .fold(f64::NEG_INFINITY, f64::max)
                    .min(h - 1.0),
            ];
            let depth = (t_cw * Point3::from(b.center)).z;
            let far = corners.iter().map(|c| c.z).fold(0.0, f64::max);
            (bbox[2] - bbox[0] >= 4.0 && bbox[3] - bbox[1] >= 4.0 && depth < 45.0).then_some(
                Visible {
                    car,
                    hull: hl,
                    bbox,
                    depth,
                    far,
                },
            )
        })
        .collect();
    out.sort_by(|a, b| a.depth.total_cmp(&b.depth));
    out
}

/// The frame's observation with keypoints hidden behind nearer cars removed and tagged with
/// their instance (1 + index into the detections of the mask holding them, smallest first), and the detections
/// (`None` mask until [`masks`] fills them).
fn frame(
    s: &Street,
    i: usize,
    strip_track_ids: bool,
) -> (FrameObservation, Vec<(Detection, u32)>, Vec<Visible>) {
    let t_cw = s.gt[i].inverse();
    let mut obs = observe(
        &s.world,
        &s.cam,
        &s.gt[i],
        i as u64,
        // A quarter of the visible points missed per frame (the rendered front-end misses
        // more): keyframes come every few metres, as in the rendered drive.
        &ObservationNoise {
            dropout: 0.25,
            ..ObservationNoise::default()
        },
        7,
    );
    let vis = visible_cars(s, &t_cw);
    obs.keypoints.retain(|k| {
        let (x, y) = (k.x as f64, k.y as f64);
        !(k.depth > 0.0
            && vis
                .iter()
                .any(|v| inside(&v.hull, x, y) && (k.depth as f64) > v.far + 0.5))
    });
    // Detection order: by car id; instance of a keypoint: smallest box area first.
    let mut order: Vec<usize> = (0..vis.len()).collect();
    order.sort_by_key(|&j| vis[j].car);
    let dets: Vec<(Detection, u32)> = order
        .iter()
        .map(|&j| {
            let v = &vis[j];
            (
                Detection {
                    class_id: 1,
                    score: 0.9,
                    bbox: v.bbox.map(|x| x as f32),
                    mask: None,
                    track_id: if strip_track_ids { 0 } else { 100 + v.car },
                },
                v.car,
            )
        })
        .collect();
    let area = |v: &Visible| (v.bbox[2] - v.bbox[0]) * (v.bbox[3] - v.bbox[1]);
    for k in obs.keypoints.iter_mut() {
        let (x, y) = (k.x as f64, k.y as f64);
        k.instance = order
            .iter()
            .enumerate()
            .filter(|(_, j)| {
                // The mask: the hull minus nearer cars' hulls (as `masks` draws it).
                let v = &vis[**j];
                inside(&v.hull, x, y)
                    && !vis
                        .iter()
                        .any(|o| o.depth < v.depth && inside(&o.hull, x, y))
            })
            .min_by(|a, b| area(&vis[*a.1]).total_cmp(&area(&vis[*b.1])))
            .map_or(0, |(n, _)| n as u32 + 1);
    }
    let vis_sorted: Vec<Visible> = order
        .into_iter()
        .map(|j| Visible {
            car: vis[j].car,
            hull: vis[j].hull.clone(),
            bbox: vis[j].bbox,
            depth: vis[j].depth,
            far: vis[j].far,
        })
        .collect();
    (obs, dets, vis_sorted)
}

/// Masks of the detections: each car's hull minus the hulls of nearer cars.
fn masks(s: &Street, dets: &mut [(Detection, u32)], vis: &[Visible]) {
    let (w, h) = (s.cam.width, s.cam.height);
    for (n, v) in vis.iter().enumerate() {
        let mut bm = vec![0u8; (w * h) as usize];
        for y in v.bbox[1] as u32..=(v.bbox[3] as u32).min(h - 1) {
            for x in v.bbox[0] as u32..=(v.bbox[2] as u32).min(w - 1) {
                let (fx, fy) = (x as f64 + 0.5, y as f64 + 0.5);
                if inside(&v.hull, fx, fy)
                    && !vis
                        .iter()
                        .any(|o| o.depth < v.depth && inside(&o.hull, fx, fy))
                {
                    bm[(y * w + x) as usize] = 1;
                }
            }
        }
        dets[n].0.mask = Some(RleMask::encode(w, h, &bm).unwrap());
    }
}

/// An oracle shape worker: the job's object as seen from its newest view (the true relative
/// pose of the car it holds most points of, perturbed by a few centimetres and 0.02 rad),
/// with the true dimensions.
fn oracle(s: &Street, job: &ShapeJob, rng: &mut Rng) -> ShapeResult {
    let view = job.views.iter().max_by_key(|v| v.frame_id).unwrap();
    let car = s
        .cars
        .iter()
        .max_by_key(|(_, b)| job.points.iter().filter(|p| b.contains(p, 0.5)).count())
        .map(|(c, _)| *c)
        .unwrap();
    let truth = &s.cars[&car];
    let t_co = s.gt[view.frame_id as usize].inverse() * truth.pose();
    let noise = Se3::from_parts(
        nalgebra::Translation3::new(
            rng.uniform(-0.05, 0.05),
            rng.uniform(-0.05, 0.05),
            rng.uniform(-0.05, 0.05),
        ),
        UnitQuaternion::from_euler_angles(0.0, rng.uniform(-0.02, 0.02), 0.0),
    );
    let t_wo = view.pose_wc * t_co * noise;
    let scale = normalisation_scale(&truth.dimensions);
    let mut information = [0.0; 49];
    for i in 0..7 {
        information[i * 8] = if i < 3 { 4e4 } else { 4e3 };
    }
    let d = truth.half();
    let mesh_vertices: Vec<[f32; 3]> = (0..8)
        .map(|c| {
            [
                if c & 1 == 0 { -d.x } else { d.x } as f32,
                if c & 2 == 0 { -d.y } else { d.y } as f32,
                if c & 4 == 0 { -d.z } else { d.z } as f32,
            ]
        })
        .collect();
    ShapeResult {
        object_id: job.object_id,
        revision: job.revision,
        worker: job.worker,
        config: job.config,
        code_w: vec![0.0; 16],
        code_z: vec![0.0; 16],
        pose: Sim3::from_isometry(t_wo, scale),
        information,
        dimensions: truth.dimensions,
        mesh_vertices,
        mesh_triangles: vec![[0, 1, 2], [1, 3, 2]],
        initial_cost: 0.1,
        final_cost: 1e-3,
        cost_surface: 1e-3,
        cost_mask: 0.0,
        cost_depth: 0.0,
        cost_prior: 0.0,
        iterations: 5,
        status: FitStatus::Converged,
        reason: String::new(),
    }
}

/// A published object at the end of a run.
struct Estimate {
    /// Observations as (frame, car).
    obs: Vec<(u64, u32)>,
    /// Last box initialisation.
    init: Option<Box3>,
    /// Box of its node in the joint graph (fitted objects).
    node: Option<Box3>,
    /// Frame of its newest keyframe.
    frame: u64,
    /// That keyframe's estimated `T_cw`.
    t_cw: Se3,
}

/// The object map's settings: the defaults with Q = 3 (the synthetic tracker makes a keyframe
/// every 5-10 m, so a car is seen in 2-5 keyframes within 25 m; the rendered drive of
/// `sim_objects.rs` checks Q = 5).
fn params() -> ObjectParams {
    ObjectParams {
        q: 3,
        ..ObjectParams::default()
    }
}

struct Outcome {
    /// Published objects by id.
    objects: BTreeMap<u64, Estimate>,
    /// Seen cars per keyframe frame.
    seen: BTreeMap<u64, Vec<u32>>,
    fitted: usize,
    ate: f64,
}

/// The object map's side of a run: keyframes wait for their local mapping, then go to the
/// object map (as the mapper does).
struct Objects {
    map: ObjectMap,
    queue: ResultQueue,
    rng: Rng,
    fit: bool,
    /// Made keyframes waiting for their local mapping: frame and detections.
    waiting: BTreeMap<u64, (u64, Vec<(Detection, u32)>)>,
    /// Processed keyframes' detections by frame.
    frame_dets: BTreeMap<u64, Vec<(Detection, u32)>>,
}

impl Objects {
    /// Processes the keyframes whose local mapping is in.
    fn on_mapped(&mut self, s: &Street, tracker: &mut Tracker) {
        for kf in tracker.take_mapped_keyframes() {
            let (frame, dets) = self.waiting.remove(&kf).expect("a made keyframe");
            let instances: Vec<Detection> = dets.iter().map(|d| d.0.clone()).collect();
            let rep = self
                .map
                .on_keyframe(&mut tracker.map, &s.cam, kf, &instances)
                .unwrap();
            assert!(
                rep.invalid.is_empty(),
                "invalid instances: {:?}",
                rep.invalid
            );
            if self.fit {
                for job in &rep.jobs {
                    self.queue.push(oracle(s, job, &mut self.rng));
                }
            }
            self.frame_dets.insert(frame, dets);
        }
    }
}

fn run(s: &Street, strip_track_ids: bool, fit: bool) -> Outcome {
    // Concurrent local mapping as in the mapper (mapping_delay 3).
    let mut tracker = Tracker::new(TrackerParams::new(s.cam));
    let mut om = Objects {
        map: ObjectMap::new(params()),
        queue: ResultQueue::new(),
        rng: Rng(99),
        fit,
        waiting: BTreeMap::new(),
        frame_dets: BTreeMap::new(),
    };
    let mut seen: BTreeMap<u64, Vec<u32>> = BTreeMap::new();
    for i in 0..FRAMES {
        if fit {
            let due = om.map.due();
            assert!(
                om.queue.has_all(&due),
                "lockstep: the oracle answered every due job"
            );
            for r in om.queue.take_ready(true, &due) {
                om.map.apply_result(&mut tracker.map, &r).unwrap();
            }
        }
        let (obs, mut dets, vis) = frame(s, i, strip_track_ids);
        let r = tracker.track(&obs).unwrap();
        if let Some(kf) = r.keyframe {
            masks(s, &mut dets, &vis);
            let c = s.gt[i].translation.vector;
            seen.insert(
                i as u64,
                dets.iter()
                    .zip(&vis)
                    .filter(|((_, car), v)| {
                        v.bbox[3] - v.bbox[1] + 1.0 >= MIN_HEIGHT_PX
                            && (s.cars[car].center - c).norm() <= RANGE
                    })
                    .map(|((_, car), _)| *car)
                    .collect(),
            );
            om.waiting.insert(kf, (i as u64, dets));
        }
        om.on_mapped(s, &mut tracker);
        let _ = om.map.take_updates(&tracker.map);
    }
    tracker.finish().unwrap();
    om.on_mapped(s, &mut tracker);
    if fit {
        for r in om.queue.take_ready(false, &[]) {
            om.map.apply_result(&mut tracker.map, &r).unwrap();
        }
    }
    let (objects, frame_dets) = (&om.map, &om.frame_dets);
    let map = &tracker.map;
    let mut out = BTreeMap::new();
    let mut fitted = 0;
    for (id, o) in objects.objects() {
        if o.state == ObjectState::Tentative {
            continue;
        }
        fitted += (o.state == ObjectState::Fitted) as usize;
        let obs: Vec<(u64, u32)> = o
            .observations
            .values()
            .map(|ob| (ob.frame_id, frame_dets[&ob.frame_id][ob.index].1))
            .collect();
        let Some((_, newest)) = o
            .observations
            .iter()
            .rev()
            .find(|(kf, _)| map.keyframes.contains_key(*kf))
        else {
            continue;
        };
        let kf = o
            .observations
            .iter()
            .rev()
            .find(|(kf, _)| map.keyframes.contains_key(*kf))
            .map(|(k, _)| *k)
            .unwrap();
        let node = (o.state == ObjectState::Fitted)
            .then(|| objects.current_box(*id, map))
            .flatten();
        out.insert(
            *id,
            Estimate {
                obs,
                init: o.init_box,
                node,
                frame: newest.frame_id,
                t_cw: map.keyframes[&kf].t_cw,
            },
        );
    }
    let traj = tracker.trajectory();
    let (est, gt): (Vec<Se3>, Vec<Se3>) = traj.iter().map(|(f, p)| (*p, s.gt[*f as usize])).unzip();
    let ate = nfslam_eval::ate(&est, &gt, false).map_or(f64::NAN, |a| a.rmse);
    Outcome {
        objects: out,
        seen,
        fitted,
        ate,
    }
}

struct Metrics {
    qualifying: usize,
    exactly_one: usize,
    precision: f64,
    recall: f64,
    iou_init: Vec<f64>,
    iou_node: Vec<f64>,
    /// Node centre error in its keyframe's camera, metres (fitted main objects).
    node_err: Vec<f64>,
}

fn evaluate(s: &Street, out: &Outcome, q: usize) -> Metrics {
    let mut seen_kfs: BTreeMap<u32, Vec<u64>> = BTreeMap::new();
    for (f, cars) in &out.seen {
        for c in cars {
            seen_kfs.entry(*c).or_default().push(*f);
        }
    }
    eprintln!(
        "{} keyframes {:?}; keyframes seeing each car: {:?}",
        out.seen.len(),
        out.seen.keys().collect::<Vec<_>>(),
        seen_kfs
            .iter()
            .map(|(c, v)| (*c, v.len()))
            .collect::<Vec<_>>()
    );
    let qualifying: Vec<u32> = seen_kfs
        .iter()
        .filter(|(_, v)| v.len() >= q)
        .map(|(c, _)| *c)
        .collect();
    let majority: BTreeMap<u64, u32> = out
        .objects
        .iter()
        .map(|(id, e)| {
            let mut n: BTreeMap<u32, usize> = BTreeMap::new();
            for (_, c) in &e.obs {
                *n.entry(*c).or_default() += 1;
            }
            (
                *id,
                *n.iter()
                    .max_by(|a, b| a.1.cmp(b.1).then(b.0.cmp(a.0)))
                    .unwrap()
                    .0,
            )
        })
        .collect();
    let (mut good, mut total) = (0usize, 0usize);
    for (id, e) in &out.objects {
        total += e.obs.len();
        good += e.obs.iter().filter(|(_, c)| *c == majority[id]).count();
    }
    let (mut found, mut wanted, mut exactly_one) = (0, 0, 0);
    let (mut iou_init, mut iou_node, mut node_err) = (Vec::new(), Vec::new(), Vec::new());
    for car in &qualifying {
        let mine: Vec<u64> = majority
            .iter()
            .filter(|(_, c)| *c == car)
            .map(|(o, _)| *o)
            .collect();
        exactly_one += (mine.len() == 1) as usize;
        if mine.len() != 1 {
            eprintln!(
                "car {car} (seen at {:?}): objects {:?}",
                seen_kfs[car],
                mine.iter()
                    .map(|o| (*o, &out.objects[o].obs))
                    .collect::<Vec<_>>()
            );
            for o in &mine {
                let e = &out.objects[o];
                eprintln!(
                    "  object {o}: init {:?} node {:?}; truth {:?}",
                    e.init.map(|b| (b.center, b.dimensions)),
                    e.node.map(|b| (b.center, b.dimensions)),
                    (s.cars[car].center, s.cars[car].dimensions)
                );
            }
        }
        let frames = &seen_kfs[car];
        let holds = |o: &u64| {
            out.objects[o]
                .obs
                .iter()
                .filter(|(f, c)| c == car && frames.contains(f))
                .count()
        };
        wanted += frames.len();
        let Some(m) = out
            .objects
            .keys()
            .max_by(|a, b| holds(a).cmp(&holds(b)).then(b.cmp(a)))
        else {
            continue;
        };
        found += holds(m);
        if holds(m) == 0 {
            continue;
        }
        let Estimate {
            init,
            node,
            frame,
            t_cw,
            ..
        } = &out.objects[m];
        let truth = &s.cars[car];
        let tb = OrientedBox::from_rotation(
            truth.center,
            truth.rotation.to_rotation_matrix().matrix(),
            truth.dimensions.into(),
        );
        let to_gt = s.gt[*frame as usize] * t_cw;
        let place = |b: &Box3| Box3 {
            center: (to_gt * Point3::from(b.center)).coords,
            rotation: to_gt.rotation * b.rotation,
            dimensions: b.dimensions,
        };
        let iou = |b: &Box3| {
            OrientedBox::from_rotation(
                b.center,
                b.rotation.to_rotation_matrix().matrix(),
                b.dimensions.into(),
            )
            .iou(&tb)
        };
        iou_init.push(init.as_ref().map_or(0.0, |b| iou(&place(b))));
        if let Some(b) = node {
            let b = place(b);
            iou_node.push(iou(&b));
            node_err.push((b.center - truth.center).norm());
        }
    }
    Metrics {
        qualifying: qualifying.len(),
        exactly_one,
        precision: good as f64 / total.max(1) as f64,
        recall: found as f64 / wanted.max(1) as f64,
        iou_init,
        iou_node,
        node_err,
    }
}

fn median(v: &[f64]) -> f64 {
    let mut v = v.to_vec();
    v.sort_by(f64::total_cmp);
    if v.is_empty() { 0.0 } else { v[v.len() / 2] }
}

fn report(label: &str, out: &Outcome, m: &Metrics) {
    eprintln!(
        "{label}: {} published objects ({} fitted); {} qualifying cars, {} exactly one; \
         association precision {:.3} recall {:.3}; initial-box 3D IoU median {:.3} over {} \
         (min {:.3}); node IoU median {:.3} over {}, centre error median {:.3} m max {:.3} m; \
         ATE {:.3} m",
        out.objects.len(),
        out.fitted,
        m.qualifying,
        m.exactly_one,
        m.precision,
        m.recall,
        median(&m.iou_init),
        m.iou_init.len(),
        m.iou_init.iter().copied().fold(f64::INFINITY, f64::min),
        median(&m.iou_node),
        m.iou_node.len(),
        median(&m.node_err),
        m.node_err.iter().copied().fold(0.0, f64::max),
        out.ate,
    );
}

fn check_association(m: &Metrics) {
    assert!(
        m.qualifying >= 6,
        "the street has cars to find: {}",
        m.qualifying
    );
    assert_eq!(
        m.exactly_one, m.qualifying,
        "every qualifying car is exactly one object"
    );
    assert!(m.precision >= 0.95, "precision {}", m.precision);
    assert!(m.recall >= 0.95, "recall {}", m.recall);
    assert!(
        median(&m.iou_init) >= 0.5,
        "initial IoU median {}",
        median(&m.iou_init)
    );
}

/// Association and initial boxes against the street's truth, with and without track ids.
#[test]
fn parked_cars_become_one_object_each_with_a_good_initial_box() {
    let s = street(3);
    let q = params().q;
    for strip in [false, true] {
        let out = run(&s, strip, false);
        let m = evaluate(&s, &out, q);
        report(
            if strip {
                "track ids stripped"
            } else {
                "track ids kept"
            },
            &out,
            &m,
        );
        check_association(&m);
        assert!(out.ate < 0.2, "ATE {}", out.ate);
    }
}

/// Fits applied in lockstep reach the joint graph: every qualifying car is fitted, its node
/// (after local BA with concurrent local mapping) is within 0.3 m of the truth.
#[test]
fn oracle_fits_join_the_joint_graph_and_stay_on_the_truth() {
    let s = street(3);
    let q = params().q;
    let out = run(&s, false, true);
    let m = evaluate(&s, &out, q);
    report("oracle fits", &out, &m);
    check_association(&m);
    assert_eq!(
        m.iou_node.len(),
        m.qualifying,
        "every qualifying car is fitted"
    );
    assert!(
        median(&m.iou_node) >= 0.7,
        "node IoU median {}",
        median(&m.iou_node)
    );
    let worst = m.node_err.iter().copied().fold(0.0, f64::max);
    assert!(worst < 0.3, "node centre error up to {worst} m");
    assert!(out.ate < 0.2, "ATE {}", out.ate);
}
