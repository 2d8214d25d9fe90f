//! New map points from two-view triangulation between a new keyframe and its covisible
//! keyframes (ORB-SLAM2 `LocalMapping::CreateNewMapPoints` and `SearchForTriangulation`:
//! descriptor matching inside the epipolar band, among keypoints that share a bag-of-words
//! direct-index node when the nodes are given, otherwise among all free keypoints).
//!
//! Deterministic: neighbours in covisibility order (weight, then id), keypoints by index,
//! ties broken by the lower index.

use nalgebra::{Matrix3, Matrix3x4, Matrix4, Vector3};
use nfslam_geometry::{CHI2_MONO_95, CHI2_STEREO_95, Se3, StereoCamera};

use crate::frame::{Keypoint, ScalePyramid, hamming};
use crate::map::{KeyFrame, KfId, Map, PointId};
use crate::matcher::{rotation_bin, rotation_outliers};
use crate::vocab::BowVector;

/// Bag-of-words vector and direct-index node of each keypoint, per keyframe (as the tracker
/// keeps them for its keyframe database).
pub type BowIndex = std::collections::BTreeMap<KfId, (BowVector, Vec<u32>)>;

/// Settings of [`create_new_points`] (ORB-SLAM2 defaults).
#[derive(Clone, Copy, Debug)]
pub struct TriangulationParams {
    /// Covisible keyframes searched (ORB-SLAM2: 10 for stereo).
    pub neighbours: usize,
    /// Smallest baseline / median scene depth of the neighbour (ORB-SLAM2: 0.01).
    pub min_baseline_ratio: f64,
    /// Largest descriptor distance of a match (ORB-SLAM2 `TH_LOW`).
    pub max_distance: u32,
    /// Rays more parallel than this (cosine) are not triangulated unless stereo.
    pub max_cos_parallax: f64,
    /// Whether keypoint pairs that both have stereo depth are considered.
    pub stereo_pairs: bool,
    /// Largest depth of a new point in either camera, in stereo baselines (ORB-SLAM2: none).
    pub max_depth_baselines: f64,
}

impl Default for TriangulationParams {
    fn default() -> Self {
        Self {
            neighbours: 10,
            min_baseline_ratio: 0.01,
            max_distance: 50,
            max_cos_parallax: 0.9998,
            stereo_pairs: true,
            max_depth_baselines: f64::INFINITY,
        }
    }
}

/// Median depth of the keyframe's map points in its camera (`None` without points).
fn median_depth(map: &Map, k: &KeyFrame) -> Option<f64> {
    let mut z: Vec<f64> = k
        .points
        .iter()
        .flatten()
        .filter_map(|p| map.points.get(p))
        .map(|mp| (k.t_cw * nalgebra::Point3::from(mp.pos)).z)
        .collect();
    if z.is_empty() {
        return None;
    }
    z.sort_by(f64::total_cmp);
    Some(z[(z.len() - 1) / 2])
}

fn skew(t: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -t.z, t.y, t.z, 0.0, -t.x, -t.y, t.x, 0.0)
}

/// Fundamental matrix `F21` with `x2^T F21 x1 = 0` (pixel coordinates).
fn fundamental(t1: &Se3, t2: &Se3, k: &Matrix3<f64>) -> Matrix3<f64> {
    let t21 = t2 * t1.inverse();
    let r = t21.rotation.to_rotation_matrix().into_inner();
    let kinv = k.try_inverse().unwrap_or_else(Matrix3::identity);
    kinv.transpose() * skew(&t21.translation.vector) * r * kinv
}

/// Keypoints of `k` with no map point yet (in index order).
fn free_keypoints(map: &Map, k: &KeyFrame) -> Vec<usize> {
    (0..k.keypoints.len())
        .filter(|&i| k.points[i].is_none_or(|p| !map.points.contains_key(&p)))
        .collect()
}

/// Linear (DLT) triangulation from two normalised image points and `T_cw` poses.
pub fn triangulate_dlt(x1: (f64, f64), x2: (f64, f64), t1: &Se3, t2: &Se3) -> Option<Vector3<f64>> {
    let p1: Matrix3x4<f64> = t1.to_homogeneous().fixed_view::<3, 4>(0, 0).into_owned();
    let p2: Matrix3x4<f64> = t2.to_homogeneous().fixed_view::<3, 4>(0, 0).into_owned();
    let mut a = Matrix4::zeros();
    a.set_row(0, &(p1.row(2) * x1.0 - p1.row(0)));
    a.set_row(1, &(p1.row(2) * x1.1 - p1.row(1)));
    a.set_row(2, &(p2.row(2) * x2.0 - p2.row(0)));
    a.set_row(3, &(p2.row(2) * x2.1 - p2.row(1)));
    let svd = a.svd(false, true);
    let v_t = svd.v_t?;
    let (imin, _) = svd
        .singular_values
        .iter()
        .enumerate()
        .min_by(|a, b| a.1.total_cmp(b.1).then(a.0.cmp(&b.0)))?;
    let x = v_t.row(imin);
    if x[3].abs() < 1e-12 {
        return None;
    }
    let p = Vector3::new(x[0] / x[3], x[1] / x[3], x[2] / x[3]);
    p.iter().all(|c| c.is_finite()).then_some(p)
}

/// Whether the point `pw` reprojects within the chi-square gate onto keypoint `kp` of a
/// keyframe with pose `t_cw` (stereo keypoints are checked with their right column too).
fn reprojects(
    pw: &Vector3<f64>,
    t_cw: &Se3,
    kp: &Keypoint,
    cam: &StereoCamera,
    sigma2: f64,
) -> bool {
    let pc = t_cw * nalgebra::Point3::from(*pw);
    if pc.z <= 0.0 {
        return false;
    }
    let inv_z = 1.0 / pc.z;
    let u = cam.fx * pc.x * inv_z + cam.cx;
    let v = cam.fy * pc.y * inv_z + cam.cy;
    let ex = u - kp.x as f64;
    let ey = v - kp.y as f64;
    if kp.has_depth() {
        let ur = u - cam.bf() * inv_z;
        let er = ur - kp.u_right as f64;
        ex * ex + ey * ey + er * er <= CHI2_STEREO_95 * sigma2
    } else {
        ex * ex + ey * ey <= CHI2_MONO_95 * sigma2
    }
}

/// Matches free keypoints of `k1` and `k2` (both on an instance or both on the background:
/// instance ids index each frame's own detections, so only "on an object" compares across
/// frames; distance <= `max_distance`,
/// within the epipolar band, each keypoint of `k2` used once, rotation-consistent).
fn match_for_triangulation(
    map: &Map,
    k1: &KeyFrame,
    k2: &KeyFrame,
    cam: &StereoCamera,
    pyr: &ScalePyramid,
    params: &TriangulationParams,
    nodes: Option<(&[u32], &[u32])>,
) -> Vec<(usize, usize)> {
    let f21 = fundamental(&k1.t_cw, &k2.t_cw, &cam.k());
    // Epipole: the first camera centre seen by the second.
    let c1_in_2 = k2.t_cw * nalgebra::Point3::from(k1.center());
    let epipole = (c1_in_2.z > 0.0).then(|| {
        (
            cam.fx * c1_in_2.x / c1_in_2.z + cam.cx,
            cam.fy * c1_in_2.y / c1_in_2.z + cam.cy,
        )
    });
    let free2 = free_keypoints(map, k2);
    // Candidates of k2 per direct-index node (all free keypoints under one key without nodes).
    let mut groups: std::collections::BTreeMap<u32, Vec<usize>> = Default::default();
    for &i2 in &free2 {
        let key = nodes.map_or(0, |(_, n2)| n2[i2]);
        groups.entry(key).or_default().push(i2);
    }
    // best[i2] = (distance, i1)
    let mut best2: Vec<Option<(u32, usize)>> = vec![None; k2.keypoints.len()];
    for i1 in free_keypoints(map, k1) {
        let Some(cands) = groups.get(&nodes.map_or(0, |(n1, _)| n1[i1])) else {
            continue;
        };
        let a = &k1.keypoints[i1];
        let line = f21 * Vector3::new(a.x as f64, a.y as f64, 1.0);
        let norm2 = line.x * line.x + line.y * line.y;
        if norm2 <= 0.0 {
            continue;
        }
        let mut best: Option<(u32, usize)> = None;
        for &i2 in cands {
            let b = &k2.keypoints[i2];
            if (a.instance == 0) != (b.instance == 0)
                || (!params.stereo_pairs && a.has_depth() && b.has_depth())
            {
                continue;
            }
            let (u2, v2) = (b.x as f64, b.y as f64);
            let num = line.x * u2 + line.y * v2 + line.z;
            let sigma2 = pyr.factor(b.octave).powi(2);
            if num * num / norm2 >= 3.84 * sigma2 {
                continue;
            }
            let d = hamming(&a.descriptor, &b.descriptor);
            if d > params.max_distance || best.is_some_and(|(bd, _)| bd <= d) {
                continue;
            }
            // Too close to the epipole (unreliable depth), unless stereo.
            if !a.has_depth()
                && !b.has_depth()
                && let Some((ex, ey)) = epipole
                && (ex - u2).powi(2) + (ey - v2).powi(2) < 100.0 * pyr.factor(b.octave)
            {
                continue;
            }
            best = Some((d, i2));
        }
        if let Some((d, i2)) = best
            && best2[i2].is_none_or(|(bd, _)| d < bd)
        {
            best2[i2] = Some((d, i1));
        }
    }
    let mut matches: Vec<(usize, usize)> = best2
        .iter()
        .enumerate()
        .filter_map(|(i2, m)| m.map(|(_, i1)| (i1, i2)))
        .collect();
    matches.sort_unstable();
    let bins: Vec<(usize, usize)> = matches
        .iter()
        .enumerate()
        .map(|(m, &(i1, i2))| {
            (
                m,
                rotation_bin(k1.keypoints[i1].angle, k2.keypoints[i2].angle),
            )
        })
        .collect();
    let drop = rotation_outliers(&bins);
    matches
        .into_iter()
        .enumerate()
        .filter(|(m, _)| drop.binary_search(m).is_err())
        .map(|(_, x)| x)
        .collect()
}

/// The point for a match, or `None` when a gate rejects it (parallax, cheirality,
/// reprojection, scale consistency).
pub fn triangulate_match(
    k1: &KeyFrame,
    i1: usize,
    k2: &KeyFrame,
    i2: usize,
    cam: &StereoCamera,
    pyr: &ScalePyramid,
    params: &TriangulationParams,
) -> Option<Vector3<f64>> {
    let (max_cos_parallax, max_depth_baselines) =
        (params.max_cos_parallax, params.max_depth_baselines);
    let (a, b) = (&k1.keypoints[i1], &k2.keypoints[i2]);
    let norm = |k: &Keypoint| {
        (
            (k.x as f64 - cam.cx) / cam.fx,
            (k.y as f64 - cam.cy) / cam.fy,
        )
    };
    let (x1, x2) = (norm(a), norm(b));
    let r1 = k1.t_cw.rotation.inverse() * Vector3::new(x1.0, x1.1, 1.0);
    let r2 = k2.t_cw.rotation.inverse() * Vector3::new(x2.0, x2.1, 1.0);
    let cos_rays = r1.dot(&r2) / (r1.norm() * r2.norm());
    let stereo_cos = |k: &Keypoint| {
        if k.has_depth() {
            (2.0 * (cam.baseline / 2.0).atan2(k.depth as f64)).cos()
        } else {
            2.0
        }
    };
    let (cs1, cs2) = (stereo_cos(a), stereo_cos(b));
    let cos_stereo = cs1.min(cs2);
    let back = |k: &Keypoint, kf: &KeyFrame| {
        let pc = cam.backproject(k.x as f64, k.y as f64, k.depth as f64);
        (kf.pose_wc() * nalgebra::Point3::from(pc)).coords
    };
    let pw = if cos_rays < cos_stereo
        && cos_rays > 0.0
        && (a.has_depth() || b.has_depth() || cos_rays < max_cos_parallax)
    {
        triangulate_dlt(x1, x2, &k1.t_cw, &k2.t_cw)?
    } else if a.has_depth() && cs1 < cs2 {
        back(a, k1)
    } else if b.has_depth() && cs2 < cs1 {
        back(b, k2)
    } else {
        return None;
    };
    let max_z = max_depth_baselines * cam.baseline;
    if (k1.t_cw * nalgebra::Point3::from(pw)).z > max_z
        || (k2.t_cw * nalgebra::Point3::from(pw)).z > max_z
    {
        return None;
    }
    let (s1, s2) = (pyr.factor(a.octave), pyr.factor(b.octave));
    if !reprojects(&pw, &k1.t_cw, a, cam, s1 * s1) || !reprojects(&pw, &k2.t_cw, b, cam, s2 * s2) {
        return None;
    }
    let d1 = (pw - k1.center()).norm();
    let d2 = (pw - k2.center()).norm();
    if d1 <= 0.0 || d2 <= 0.0 {
        return None;
    }
    let ratio_dist = d2 / d1;
    let ratio_octave = s1 / s2;
    let factor = 1.5 * 1.2;
    if ratio_dist * factor < ratio_octave || ratio_dist > ratio_octave * factor {
        return None;
    }
    Some(pw)
}

/// Triangulates new points between keyframe `kf` and its best covisible keyframes and adds
/// them to the map with both observations (recorded in the map's change log). With `bow`,
/// only keypoints in the same direct-index node are compared (ORB-SLAM2; much faster), for
/// keyframe pairs that both have nodes. Returns the new point ids in creation order.
pub fn create_new_points(
    map: &mut Map,
    kf: KfId,
    cam: &StereoCamera,
    pyr: &ScalePyramid,
    params: &TriangulationParams,
    bow: Option<&BowIndex>,
) -> Vec<PointId> {
    let Some(k1) = map.keyframes.get(&kf) else {
        return Vec::new();
    };
    let neighbours = k1.best_covisibles(params.neighbours);
    let mut created = Vec::new();
    for n in neighbours {
        let (Some(k1), Some(k2)) = (map.keyframes.get(&kf), map.keyframes.get(&n)) else {
            continue;
        };
        let baseline = (k1.center() - k2.center()).norm();
        let Some(median) = median_depth(map, k2) else {
            continue;
        };
        if median <= 0.0 || baseline / median < params.min_baseline_ratio {
            continue;
        }
        let nodes = bow.and_then(|b| Some((b.get(&kf)?.1.as_slice(), b.get(&n)?.1.as_slice())));
        let matches = match_for_triangulation(map, k1, k2, cam, pyr, params, nodes);
        let points: Vec<(usize, usize, Vector3<f64>)> = matches
            .into_iter()
            .filter_map(|(i1, i2)| {
                triangulate_match(k1, i1, k2, i2, cam, pyr, params).map(|p| (i1, i2, p))
            })
            .collect();
        for (i1, i2, pw) in points {
            let id = map.add_point(pw, kf, i1, pyr);
            map.add_observation(id, n, i2);
            map.update_point(id, pyr);
            created.push(id);
        }
    }
    created
}

#[cfg(test)]
mod tests {

    use nalgebra::{Point3, Translation3, UnitQuaternion};
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::*;
    use crate::frame::{Descriptor, Grid};

    fn kp(cam: &StereoCamera, t_cw: &Se3, pw: &Vector3<f64>, desc: Descriptor) -> Keypoint {
        let pc = t_cw * Point3::from(*pw);
        Keypoint {
            x: (cam.fx * pc.x / pc.z + cam.cx) as f32,
            y: (cam.fy * pc.y / pc.z + cam.cy) as f32,
            octave: 0,
            angle: 0.0,
            response: 1.0,
            descriptor: desc,
            u_right: -1.0,
            depth: -1.0,
            instance: 0,
        }
    }

    fn keyframe(cam: &StereoCamera, t_cw: Se3, kps: Vec<Keypoint>) -> KeyFrame {
        let grid = Grid::new(cam, &kps);
        KeyFrame::new(0, 0, t_cw, kps, grid)
    }

    struct Scene {
        map: Map,
        kf_b: KfId,
        truth: Vec<Vector3<f64>>,
        n_anchor: usize,
    }

    /// Keyframe A at the origin, B moved by `t_b` (and yawed slightly); 20 anchor points
    /// already in the map (observed by both), then `truth` points observed by both as free
    /// keypoints without stereo depth (same index in both), then one wrong match: a keypoint
    /// of B with the descriptor of an extra point of A but 25 px off its true image position.
    fn scene(t_b: Vector3<f64>) -> Scene {
        let cam = StereoCamera::kitti_00();
        let pyr = ScalePyramid::default();
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let t_a = Se3::identity();
        let t_wb = Se3::from_parts(
            Translation3::from(t_b),
            UnitQuaternion::from_euler_angles(0.0, 0.02, 0.0),
        );
        let t_bw = t_wb.inverse();
        let mut pts = Vec::new();
        for _ in 0..(20 + 150 + 1) {
            let z = rng.random_range(8.0..40.0);
            let x = rng.random_range(-0.5..0.5) * z;
            let y = rng.random_range(-0.2..0.2) * z;
            let mut d = [0u8; 32];
            for b in d.iter_mut() {
                *b = rng.random_range(0..=255);
            }
            pts.push((Vector3::new(x, y, z), d));
        }
        let mut ka = Vec::new();
        let mut kb = Vec::new();
        for (p, d) in &pts {
            ka.push(kp(&cam, &t_a, p, *d));
            kb.push(kp(&cam, &t_bw, p, *d));
        }
        // The wrong match: B's keypoint displaced by 25 px vertically.
        kb.last_mut().unwrap().y += 25.0;
        let mut map = Map::default();
        let kf_a = map.add_keyframe(keyframe(&cam, t_a, ka));
        let kf_b = map.add_keyframe(keyframe(&cam, t_bw, kb));
        for (i, (p, _)) in pts.iter().enumerate().take(20) {
            let id = map.add_point(*p, kf_a, i, &pyr);
            map.add_observation(id, kf_b, i);
        }
        map.update_connections(kf_a);
        map.update_connections(kf_b);
        let _ = map.take_changes();
        Scene {
            map,
            kf_b,
            truth: pts.iter().map(|x| x.0).collect(),
            n_anchor: 20,
        }
    }

    #[test]
    fn triangulates_known_points_and_rejects_outliers() {
        let cam = StereoCamera::kitti_00();
        let pyr = ScalePyramid::default();
        let mut s = scene(Vector3::new(0.8, 0.0, 1.5));
        let kf_a = 0;
        let new = create_new_points(
            &mut s.map,
            kf_a,
            &cam,
            &pyr,
            &TriangulationParams::default(),
            None,
        );
        // Nearly all true points are recovered (a few may fall near the epipole or leave B's
        // image), each accurately, with both observations.
        assert!(new.len() >= 100, "{} points", new.len());
        let wrong = s.truth.len() - 1;
        for id in &new {
            let mp = &s.map.points[id];
            let i = mp.observations[&kf_a];
            assert!(i >= s.n_anchor && i < wrong, "point from keypoint {i}");
            assert_eq!(mp.observations.get(&s.kf_b), Some(&i));
            let err = (mp.pos - s.truth[i]).norm();
            assert!(err < 1e-3 * s.truth[i].z, "keypoint {i}: error {err}");
        }
        // The wrong match got no point.
        assert!(s.map.keyframes[&kf_a].points[wrong].is_none());
        // The change log reports the new points.
        let changes = s.map.take_changes();
        for id in &new {
            assert!(changes.points.contains(id));
        }
        // Deterministic: the same scene gives the same points.
        let mut s2 = scene(Vector3::new(0.8, 0.0, 1.5));
        let new2 = create_new_points(
            &mut s2.map,
            kf_a,
            &cam,
            &pyr,
            &TriangulationParams::default(),
            None,
        );
        assert_eq!(new, new2);
        for id in &new {
            assert_eq!(s.map.points[id].pos, s2.map.points[id].pos);
        }
    }

    /// Standard normal sample (Box-Muller).
    fn gauss(rng: &mut ChaCha8Rng) -> f64 {
        let u1: f64 = rng.random_range(1e-12..1.0);
        let u2: f64 = rng.random_range(0.0..1.0);
        (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
    }

    #[test]
    fn dlt_error_on_noisy_pixels_matches_the_stereo_error_model() {
        // Two cameras 1 m apart sideways (parallel axes): a two-view depth from pixels with
        // noise sigma has standard deviation z^2 / (f b) * sqrt(2) sigma (disparity error),
        // and no error without noise.
        let cam = StereoCamera::kitti_00();
        let b = 1.0;
        let t1 = Se3::identity();
        let t2 = Se3::from_parts(Translation3::new(-b, 0.0, 0.0), UnitQuaternion::identity());
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let sigma = 0.5;
        let project = |t: &Se3, p: &Vector3<f64>| {
            let c = t * Point3::from(*p);
            (cam.fx * c.x / c.z + cam.cx, cam.fy * c.y / c.z + cam.cy)
        };
        let norm = |(u, v): (f64, f64)| ((u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy);
        let (mut sum_sq, mut n, mut max_exact) = (0.0, 0, 0.0f64);
        for _ in 0..400 {
            let z = rng.random_range(8.0..20.0);
            let p = Vector3::new(rng.random_range(-4.0..4.0), rng.random_range(-1.5..1.5), z);
            let (a, c) = (project(&t1, &p), project(&t2, &p));
            let exact = triangulate_dlt(norm(a), norm(c), &t1, &t2).unwrap();
            max_exact = max_exact.max((exact - p).norm());
            let noisy = |(u, v): (f64, f64), rng: &mut ChaCha8Rng| {
                (u + sigma * gauss(rng), v + sigma * gauss(rng))
            };
            let (an, cn) = (noisy(a, &mut rng), noisy(c, &mut rng));
            let est = triangulate_dlt(norm(an), norm(cn), &t1, &t2).unwrap();
            let sd = z * z / (cam.fx * b) * std::f64::consts::SQRT_2 * sigma;
            sum_sq += ((est.z - z) / sd).powi(2);
            n += 1;
        }
        assert!(max_exact < 1e-9, "noise-free error {max_exact}");
        let normalised_rms = (sum_sq / n as f64).sqrt();
        assert!(
            (0.85..1.15).contains(&normalised_rms),
            "depth error / model = {normalised_rms}"
        );
    }

    #[test]
    fn noisy_correct_matches_pass_the_gates() {
        // Half-pixel noise on every keypoint of B: the reprojection gates (sigma 1 px at
        // level 0) keep nearly all correct matches, the points stay close to the truth.
        let cam = StereoCamera::kitti_00();
        let pyr = ScalePyramid::default();
        let mut s = scene(Vector3::new(0.8, 0.0, 1.5));
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let kb = s.map.keyframe_mut(s.kf_b).unwrap();
        for k in kb.keypoints.iter_mut() {
            k.x += (0.5 * gauss(&mut rng)) as f32;
            k.y += (0.5 * gauss(&mut rng)) as f32;
        }
        let new = create_new_points(
            &mut s.map,
            0,
            &cam,
            &pyr,
            &TriangulationParams::default(),
            None,
        );
        assert!(new.len() >= 95, "{} of 150 points", new.len());
        for id in &new {
            let mp = &s.map.points[id];
            let i = mp.observations[&0];
            let z = s.truth[i].z;
            // 1.5 m baseline mostly forward: allow 5x the sideways-stereo depth error model.
            let sd = z * z / (cam.fx * 0.8) * std::f64::consts::SQRT_2 * 0.5;
            assert!(
                (mp.pos - s.truth[i]).norm() < 5.0 * sd + 0.05,
                "keypoint {i}"
            );
        }
        s.map.check_consistency().unwrap();
    }

    #[test]
    fn gates_reject_bad_geometry() {
        let cam = StereoCamera::kitti_00();
        let pyr = ScalePyramid::default();
        let s = scene(Vector3::new(0.8, 0.0, 1.5));
        let ka = &s.map.keyframes[&0];
        let kb = &s.map.keyframes[&s.kf_b];
        let i = s.n_anchor + 3;
        let tp = TriangulationParams::default();
        let no_mono = TriangulationParams {
            max_cos_parallax: 0.0,
            ..tp
        };
        // The correct match passes.
        assert!(triangulate_match(ka, i, kb, i, &cam, &pyr, &tp).is_some());
        // Off the epipolar line: the DLT point reprojects badly.
        let wrong = s.truth.len() - 1;
        assert!(triangulate_match(ka, wrong, kb, wrong, &cam, &pyr, &tp).is_none());
        // Scale inconsistency: same distance but 7 pyramid levels apart.
        let mut kb7 = (**kb).clone();
        kb7.keypoints[i].octave = 7;
        // Keep the reprojection gate passing (sigma of level 7 is larger) so only scale fails.
        assert!(triangulate_match(ka, i, &kb7, i, &cam, &pyr, &tp).is_none());
        // Too little parallax for a monocular pair.
        assert!(triangulate_match(ka, i, kb, i, &cam, &pyr, &no_mono).is_none());
    }

    #[test]
    fn tiny_baseline_creates_nothing() {
        let cam = StereoCamera::kitti_00();
        let pyr = ScalePyramid::default();
        let mut s = scene(Vector3::new(0.001, 0.0, 0.002));
        let n = s.map.points.len();
        let new = create_new_points(
            &mut s.map,
            0,
            &cam,
            &pyr,
            &TriangulationParams::default(),
            None,
        );
        assert!(new.is_empty());
        assert_eq!(s.map.points.len(), n);
    }
}
