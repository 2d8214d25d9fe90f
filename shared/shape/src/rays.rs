//! Pixel rays of the views of one object for the mask and depth terms (paper IV-B).
//!
//! Per usable view:
//! * **Box rays**: `rays_per_view` pixels of the 2D box (clipped to the image, so no ray leaves
//!   it), one per cell of a stratified grid over the box, jittered by the seeded RNG; each is
//!   labelled by the mask: inside (`m_r = 0`, must hit the surface) or outside (`m_r = 1`, must
//!   miss). With `background_only` (the DSP-SLAM rendering term) only pixels outside the mask
//!   of the box widened by `box_expand` pixels are kept (DSP-SLAM's background rays). A pixel
//!   outside the mask that the view's `occluded` mask marks (hidden by a nearer instance) is
//!   unknown, not background: no box ray there (neither the must-miss mask ray nor the
//!   escape depth it implies); the grid and its jitter are drawn as without occluders, so the
//!   remaining rays are the same pixels.
//! * **Depth rays**: one per measured depth `(u, v, d)` inside the image and the box (at most
//!   `max_depth_rays`, evenly subsampled), with `d` as target.
//! * Samples: `samples_per_ray` camera depths `d_i = d_min + i (d_max - d_min) / (N - 1)` with
//!   `[d_min, d_max] = z_c -+ margin s`, where `z_c` is the camera depth of the object centre
//!   and `s` its normalisation scale (the radius of the unit sphere in metres), both from the
//!   object's initial pose, fixed for the fit (DSP-SLAM's range with margin 1); the escape
//!   event has depth `d_far = 1.1 d_max` (DSP-SLAM's background depth).
//!
//! A ray is stored in the world frame: camera centre `o` and direction `r = R_wc K^-1 (u, v,
//! 1)`, so that the sample at camera depth `d` is `o + d r`.

use crate::object::{Mask, View};
use crate::pose::Similarity;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// What the terms read from a ray.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ray {
    /// Index of the view (in the problem's views).
    pub view: u32,
    /// Camera centre (world).
    pub origin: [f64; 3],
    /// Direction with unit camera depth (world).
    pub dir: [f64; 3],
    /// Pixel (u, v).
    pub pixel: [f64; 2],
    /// Mask label: `Some(false)` inside the mask (m_r = 0), `Some(true)` outside (m_r = 1),
    /// None for a depth ray.
    pub outside_mask: Option<bool>,
    /// Measured depth of a depth ray (None for box rays).
    pub depth: Option<f64>,
}

/// Depth sampling of one view.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ViewSampling {
    /// First sample depth.
    pub d_min: f64,
    /// Depth step between samples.
    pub d_step: f64,
    /// Escape depth d_{N+1}.
    pub d_far: f64,
}

/// Ray sampling settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RayOptions {
    /// Box rays per view.
    pub rays_per_view: usize,
    /// Samples per ray, N_r.
    pub samples_per_ray: usize,
    /// Half depth range in units of the object scale.
    pub margin: f64,
    /// Depth rays per view at most.
    pub max_depth_rays: usize,
    /// Box rays outside the mask only (DSP-SLAM's background rays).
    pub background_only: bool,
    /// Pixels the box is widened by before sampling (clipped to the image).
    pub box_expand: f64,
}

impl Default for RayOptions {
    fn default() -> Self {
        RayOptions {
            rays_per_view: 200,
            samples_per_ray: 50,
            margin: 1.0,
            max_depth_rays: 100,
            background_only: false,
            box_expand: 0.0,
        }
    }
}

/// The view's sampling and its rays, or why it has none.
pub fn view_rays(
    view: &View,
    view_index: u32,
    t_world_object: &Similarity,
    opts: &RayOptions,
    seed: u64,
    out: &mut Vec<Ray>,
) -> Result<(ViewSampling, usize), String> {
    let cam = &view.camera;
    let t_cw = view.t_world_camera.inverse();
    let zc = t_cw.apply(t_world_object.translation)[2];
    let s = t_world_object.scale;
    let d_min = (zc - opts.margin * s).max(0.1);
    let d_max = zc + opts.margin * s;
    if d_max <= d_min {
        return Err(format!(
            "box behind the camera (object centre at depth {zc:.2} m)"
        ));
    }
    let n = opts.samples_per_ray.max(2);
    let sampling = ViewSampling {
        d_min,
        d_step: (d_max - d_min) / (n - 1) as f64,
        d_far: 1.1 * d_max,
    };
    let (w, h) = (cam.width as f64, cam.height as f64);
    let e = opts.box_expand;
    let x0 = (view.bbox.x_min - e).max(0.0).round();
    let y0 = (view.bbox.y_min - e).max(0.0).round();
    let x1 = (view.bbox.x_max + e).min(w - 1.0).round();
    let y1 = (view.bbox.y_max + e).min(h - 1.0).round();
    if x1 < x0 || y1 < y0 {
        return Err("box outside the image".into());
    }
    let r = &view.t_world_camera.rotation;
    let origin = view.t_world_camera.translation;
    let ray = |u: f64, v: f64| -> [f64; 3] {
        let c = [(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, 1.0];
        [
            r[0][0] * c[0] + r[0][1] * c[1] + r[0][2] * c[2],
            r[1][0] * c[0] + r[1][1] * c[1] + r[1][2] * c[2],
            r[2][0] * c[0] + r[2][1] * c[1] + r[2][2] * c[2],
        ]
    };
    let start = out.len();
    // Box rays: a stratified grid of about rays_per_view cells with the box's aspect.
    if let Some(mask) = &view.mask {
        let want = opts.rays_per_view;
        let (bw, bh) = (x1 - x0 + 1.0, y1 - y0 + 1.0);
        let mut rng = ChaCha8Rng::seed_from_u64(
            seed ^ (view.frame_id.wrapping_mul(0x9e37_79b9_7f4a_7c15)) ^ view_index as u64,
        );
        // With background_only most cells fall inside the mask: oversample, keep the first
        // `want` outside pixels of a shuffled grid.
        let cells = if opts.background_only { 4 * want } else { want };
        if want > 0 {
            let gx = ((cells as f64 * bw / bh).sqrt().round() as usize).clamp(1, bw as usize);
            let gy = (cells / gx).clamp(1, bh as usize);
            let mut px: Vec<(f64, f64)> = Vec::with_capacity(gx * gy);
            for j in 0..gy {
                for i in 0..gx {
                    let u = x0 + ((i as f64 + rng.random::<f64>()) * bw / gx as f64).floor();
                    let v = y0 + ((j as f64 + rng.random::<f64>()) * bh / gy as f64).floor();
                    px.push((u.min(x1), v.min(y1)));
                }
            }
            if let Some(occ) = &view.occluded {
                px.retain(|&(u, v)| mask_contains(mask, u, v) || !mask_contains(occ, u, v));
            }
            if opts.background_only {
                px.retain(|&(u, v)| !mask_contains(mask, u, v));
                if px.len() > want {
                    let m = px.len();
                    px = (0..want).map(|k| px[k * m / want]).collect();
                }
            }
            for (u, v) in px {
                out.push(Ray {
                    view: view_index,
                    origin,
                    dir: ray(u, v),
                    pixel: [u, v],
                    outside_mask: Some(!mask_contains(mask, u, v)),
                    depth: None,
                });
            }
        }
    }
    // Depth rays.
    let b = &view.bbox;
    let ok: Vec<usize> = (0..view.depths.len())
        .filter(|&k| {
            let d = &view.depths[k];
            d.u.is_finite()
                && d.v.is_finite()
                && d.depth.is_finite()
                && d.depth > 0.0
                && d.u >= -0.5
                && d.v >= -0.5
                && d.u < w - 0.5
                && d.v < h - 0.5
                && d.u >= b.x_min - 0.5
                && d.u <= b.x_max + 0.5
                && d.v >= b.y_min - 0.5
                && d.v <= b.y_max + 0.5
        })
        .collect();
    let dropped = view.depths.len() - ok.len();
    let m = ok.len();
    let keep = m.min(opts.max_depth_rays);
    for k in 0..keep {
        let d = &view.depths[ok[k * m / keep.max(1)]];
        out.push(Ray {
            view: view_index,
            origin,
            dir: ray(d.u, d.v),
            pixel: [d.u, d.v],
            outside_mask: None,
            depth: Some(d.depth),
        });
    }
    if out.len() == start {
        return Err(if view.mask.is_none() && view.depths.is_empty() {
            "no mask and no depths".into()
        } else {
            "no usable rays in the box".into()
        });
    }
    Ok((sampling, dropped))
}

fn mask_contains(mask: &Mask, u: f64, v: f64) -> bool {
    mask.contains(u.round() as i64, v.round() as i64)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::object::{Box2, Camera};

    /// A 1241x376 view with box [100, 199] x [50, 129]; the instance covers the columns
    /// below 150 of the box, a nearer car the columns from 140 on and the rows below 100
    /// (overlapping the mask on columns 140-149, where the mask wins).
    fn view(occluded: bool) -> View {
        let inside = |x: u32, _y: u32| x < 150;
        let hidden = |x: u32, y: u32| x >= 140 && y < 100;
        View {
            frame_id: 3,
            t_world_camera: Similarity::identity(),
            camera: Camera {
                fx: 718.0,
                fy: 718.0,
                cx: 607.0,
                cy: 185.0,
                width: 1241,
                height: 376,
            },
            bbox: Box2 {
                x_min: 100.0,
                y_min: 50.0,
                x_max: 199.0,
                y_max: 129.0,
            },
            mask: Some(Mask::from_fn(100, 50, 100, 80, inside)),
            occluded: occluded.then(|| Mask::from_fn(90, 40, 120, 100, hidden)),
            depths: Vec::new(),
        }
    }

    fn rays(view: &View, opts: &RayOptions) -> Vec<Ray> {
        let t_wo = Similarity::from_quaternion([0.0, 0.0, 0.0, 1.0], [-5.0, -1.5, 12.0], 2.0);
        let mut out = Vec::new();
        view_rays(view, 0, &t_wo, opts, 11, &mut out).unwrap();
        out
    }

    fn on_occluder(r: &Ray) -> bool {
        let (u, v) = (r.pixel[0].round(), r.pixel[1].round());
        u >= 140.0 && v < 100.0
    }

    #[test]
    fn no_box_ray_lands_on_occluder_pixels_outside_the_mask() {
        let opts = RayOptions::default();
        let free = rays(&view(false), &opts);
        let hidden = rays(&view(true), &opts);
        // Without the occluder, must-miss rays fall on its pixels (the case being removed).
        let free_on = free
            .iter()
            .filter(|r| r.outside_mask == Some(true) && on_occluder(r))
            .count();
        assert!(free_on > 20, "{free_on} outside rays on the occluder");
        // With it: none, and the mask's own rays (also those under the occluder) unchanged.
        assert!(
            hidden
                .iter()
                .all(|r| r.outside_mask == Some(false) || !on_occluder(r))
        );
        assert!(
            hidden
                .iter()
                .any(|r| r.outside_mask == Some(false) && on_occluder(r))
        );
        let kept: Vec<Ray> = free
            .iter()
            .copied()
            .filter(|r| r.outside_mask == Some(false) || !on_occluder(r))
            .collect();
        assert_eq!(hidden, kept);
        assert_eq!(hidden.len(), free.len() - free_on);
        // Outside rays remain off the occluder (true background of the box).
        assert!(hidden.iter().any(|r| r.outside_mask == Some(true)));
        // Deterministic.
        assert_eq!(hidden, rays(&view(true), &opts));
    }

    #[test]
    fn background_rays_skip_occluder_pixels() {
        let opts = RayOptions {
            background_only: true,
            box_expand: 5.0,
            ..RayOptions::default()
        };
        let free = rays(&view(false), &opts);
        let hidden = rays(&view(true), &opts);
        assert!(free.iter().any(on_occluder));
        assert!(hidden.iter().all(|r| r.outside_mask == Some(true)));
        assert!(!hidden.iter().any(on_occluder));
        assert!(hidden.len() > opts.rays_per_view / 2, "{}", hidden.len());
        assert_eq!(hidden, rays(&view(true), &opts));
    }
}
