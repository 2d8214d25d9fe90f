//! Meshing a shape code: marching cubes (nfslam-mesh) on the decoder.

use crate::model::ShapeModel;
use nfslam_mesh::Mesh;

/// Zero level set of F_theta(., z) in the normalized frame on `[-1, 1]^3` with `resolution`
/// cells per axis; normals from the decoder's SDF gradient.
pub fn decoder_mesh(model: &ShapeModel, z: &[f64], resolution: usize) -> Mesh {
    let mut ws = model.decoder.workspace(8192);
    nfslam_mesh::marching_cubes(
        |pts, out| {
            for (pc, oc) in pts.chunks(8192).zip(out.chunks_mut(8192)) {
                model.decoder.forward(pc, z, &mut ws);
                oc.copy_from_slice(ws.sdf());
            }
        },
        [-1.0; 3],
        [1.0; 3],
        resolution,
    )
}
