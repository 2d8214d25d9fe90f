//! ORB matching pieces (ORB-SLAM2 `ORBmatcher`): search by projection with an octave-scaled
//! radius, descriptor matching with a ratio test, and the rotation-consistency histogram.

use nalgebra::Vector3;
use nfslam_geometry::{Se3, StereoCamera};

use crate::frame::{Descriptor, Grid, Keypoint, ScalePyramid, hamming};

/// Strict descriptor distance threshold.
pub const TH_LOW: u32 = 50;
/// Loose descriptor distance threshold.
pub const TH_HIGH: u32 = 100;
/// Number of bins of the rotation histogram.
pub const HISTO_LENGTH: usize = 30;

/// The features of the frame being tracked and their current associations.
#[derive(Clone, Debug)]
pub struct Frame {
    /// Keypoints.
    pub keypoints: Vec<Keypoint>,
    /// Feature grid.
    pub grid: Grid,
    /// Associated map point per keypoint.
    pub points: Vec<Option<u64>>,
    /// Outlier flag per keypoint (from pose optimisation).
    pub outlier: Vec<bool>,
    /// Current estimate `T_cw`.
    pub t_cw: Se3,
}

impl Frame {
    /// A frame without associations.
    pub fn new(cam: &StereoCamera, keypoints: Vec<Keypoint>, t_cw: Se3) -> Self {
        let grid = Grid::new(cam, &keypoints);
        let n = keypoints.len();
        Self {
            keypoints,
            grid,
            points: vec![None; n],
            outlier: vec![false; n],
            t_cw,
        }
    }
}

/// Keeps the indices of the three most populated rotation bins (ORB-SLAM2
/// `ComputeThreeMaxima`: the 2nd and 3rd only when above 10 % of the first).
pub fn three_maxima(hist: &[Vec<usize>]) -> [Option<usize>; 3] {
    let mut m = [(0usize, None::<usize>); 3];
    for (i, h) in hist.iter().enumerate() {
        let s = h.len();
        if s > m[0].0 {
            m[2] = m[1];
            m[1] = m[0];
            m[0] = (s, Some(i));
        } else if s > m[1].0 {
            m[2] = m[1];
            m[1] = (s, Some(i));
        } else if s > m[2].0 {
            m[2] = (s, Some(i));
        }
    }
    let keep = |k: usize| {
        if (m[k].0 as f64) < 0.1 * m[0].0 as f64 {
            None
        } else {
            m[k].1
        }
    };
    [m[0].1, keep(1), keep(2)]
}

/// Rotation bin of the angle difference of two keypoints.
pub fn rotation_bin(a: f32, b: f32) -> usize {
    let mut rot = a - b;
    if rot < 0.0 {
        rot += 360.0;
    }
    let bin = (rot * (HISTO_LENGTH as f32 / 360.0)).round() as usize;
    bin % HISTO_LENGTH
}

/// Drops matches outside the three dominant rotation bins; `matches` holds
/// `(query index, rotation bin)`; returns the indices to drop.
pub fn rotation_outliers(matches: &[(usize, usize)]) -> Vec<usize> {
    let mut hist = vec![Vec::new(); HISTO_LENGTH];
    for &(i, b) in matches {
        hist[b].push(i);
    }
    let keep = three_maxima(&hist);
    let mut drop = Vec::new();
    for (b, h) in hist.iter().enumerate() {
        if !keep.contains(&Some(b)) {
            drop.extend(h.iter().copied());
        }
    }
    drop.sort_unstable();
    drop
}

/// A map point to be searched in a frame.
#[derive(Clone, Copy, Debug)]
pub struct ProjectionQuery {
    /// Map point id.
    pub id: u64,
    /// World position.
    pub pos: Vector3<f64>,
    /// Descriptor.
    pub descriptor: Descriptor,
    /// Level range of candidate keypoints.
    pub min_level: i32,
    /// Level range of candidate keypoints.
    pub max_level: i32,
    /// Search radius in pixels (already scaled by the octave).
    pub radius: f64,
    /// Angle of the keypoint the point was matched to before (for the rotation check).
    pub angle: Option<f32>,
}

/// Searches each query around its projection into `frame` (at `frame.t_cw`), only among
/// keypoints not yet associated; the right-image column must agree within the radius when the
/// keypoint has a stereo match. Ratio test `ratio` (ORB-SLAM2: 0.8 for the local map, none
/// for frame-to-frame: pass 1.0) applied when the two best candidates are on the same level.
/// Returns the number of new associations.
pub fn search_by_projection(
    cam: &StereoCamera,
    frame: &mut Frame,
    queries: &[ProjectionQuery],
    ratio: f64,
    check_rotation: bool,
) -> usize {
    let mut cand = Vec::new();
    let mut matched: Vec<(usize, usize)> = Vec::new();
    // Best query per keypoint (so two queries never take the same keypoint).
    let mut taken: Vec<Option<(u32, usize)>> = vec![None; frame.keypoints.len()];
    for (qi, q) in queries.iter().enumerate() {
        let pc = frame.t_cw.rotation * q.pos + frame.t_cw.translation.vector;
        let Some(z) = cam.project(&pc) else { continue };
        if !cam.contains(z.u_left, z.v) {
            continue;
        }
        frame.grid.features_in_area(
            &frame.keypoints,
            z.u_left,
            z.v,
            q.radius,
            (q.min_level, q.max_level),
            &mut cand,
        );
        let (mut best, mut best2, mut best_idx, mut best_lvl, mut best_lvl2) =
            (u32::MAX, u32::MAX, usize::MAX, -1i32, -1i32);
        for &i in &cand {
            if frame.points[i].is_some() {
                continue;
            }
            let k = &frame.keypoints[i];
            if k.u_right >= 0.0 && (z.u_right - k.u_right as f64).abs() > q.radius {
                continue;
            }
            let d = hamming(&q.descriptor, &k.descriptor);
            if d < best {
                best2 = best;
                best_lvl2 = best_lvl;
                best = d;
                best_idx = i;
                best_lvl = k.octave as i32;
            } else if d < best2 {
                best2 = d;
                best_lvl2 = k.octave as i32;
            }
        }
        if best > TH_HIGH {
            continue;
        }
        if ratio < 1.0 && best_lvl == best_lvl2 && best as f64 > ratio * best2 as f64 {
            continue;
        }
        match taken[best_idx] {
            Some((d, _)) if d <= best => {}
            _ => taken[best_idx] = Some((best, qi)),
        }
    }
    for (i, t) in taken.iter().enumerate() {
        if let Some((_, qi)) = *t {
            let bin = queries[qi]
                .angle
                .map_or(0, |a| rotation_bin(a, frame.keypoints[i].angle));
            matched.push((i, bin));
        }
    }
    let drop = if check_rotation {
        rotation_outliers(&matched)
    } else {
        Vec::new()
    };
    let mut n = 0;
    for &(i, _) in &matched {
        if drop.binary_search(&i).is_ok() {
            continue;
        }
        let (_, qi) = taken[i].unwrap();
        frame.points[i] = Some(queries[qi].id);
        frame.outlier[i] = false;
        n += 1;
    }
    n
}

/// Brute-force descriptor matching of `frame` keypoints against keyframe keypoints that carry
/// map points (stand-in for ORB-SLAM2's bag-of-words `SearchByBoW`): best distance below
/// [`TH_LOW`], ratio 0.7 to the second best, rotation check. `kf_points[i]` is the point of
/// keypoint `i`. Returns the number of associations.
pub fn search_by_descriptor(
    frame: &mut Frame,
    kf_keypoints: &[Keypoint],
    kf_points: &[Option<u64>],
    pyr: &ScalePyramid,
) -> usize {
    let _ = pyr;
    let mut taken: Vec<Option<(u32, usize)>> = vec![None; frame.keypoints.len()];
    for (ki, (kk, kp)) in kf_keypoints.iter().zip(kf_points).enumerate() {
        if kp.is_none() {
            continue;
        }
        let (mut best, mut best2, mut bi) = (u32::MAX, u32::MAX, usize::MAX);
        for (i, fk) in frame.keypoints.iter().enumerate() {
            if frame.points[i].is_some() {
                continue;
            }
            let d = hamming(&kk.descriptor, &fk.descriptor);
            if d < best {
                best2 = best;
                best = d;
                bi = i;
            } else if d < best2 {
                best2 = d;
            }
        }
        if best <= TH_LOW && (best as f64) < 0.7 * best2 as f64 {
            match taken[bi] {
                Some((d, _)) if d <= best => {}
                _ => taken[bi] = Some((best, ki)),
            }
        }
    }
    let matched: Vec<(usize, usize)> = taken
        .iter()
        .enumerate()
        .filter_map(|(i, t)| {
            t.map(|(_, ki)| {
                (
                    i,
                    rotation_bin(kf_keypoints[ki].angle, frame.keypoints[i].angle),
                )
            })
        })
        .collect();
    let drop = rotation_outliers(&matched);
    let mut n = 0;
    for &(i, _) in &matched {
        if drop.binary_search(&i).is_ok() {
            continue;
        }
        let (_, ki) = taken[i].unwrap();
        frame.points[i] = kf_points[ki];
        frame.outlier[i] = false;
        n += 1;
    }
    n
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn three_maxima_and_rotation_outliers() {
        // 20 matches in bin 3, 10 in bin 4, 5 in bin 10, 1 in bin 20 (below 10 % of 20? no: 1 < 2).
        let mut m = Vec::new();
        let mut k = 0;
        for (bin, count) in [(3, 20), (4, 10), (10, 5), (20, 1)] {
            for _ in 0..count {
                m.push((k, bin));
                k += 1;
            }
        }
        let drop = rotation_outliers(&m);
        assert_eq!(drop, vec![35]);
        assert_eq!(rotation_bin(10.0, 10.0), 0);
        assert_eq!(rotation_bin(0.0, 12.0), 29);
    }
}
