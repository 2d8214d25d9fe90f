//! ObjectUpdate messages for the crate's unit tests, as the mapper sends them.

use nfslam_msgs as msgs;
use nfslam_msgs::flatbuffers::{FlatBufferBuilder, WIPOffset};

/// A header from the mapper with every other field zero.
pub(crate) fn mapper_header<'a>(fbb: &mut FlatBufferBuilder<'a>) -> WIPOffset<msgs::Header<'a>> {
    let producer = fbb.create_string("mapper");
    msgs::Header::create(
        fbb,
        &msgs::HeaderArgs {
            producer: Some(producer),
            ..Default::default()
        },
    )
}

/// What an ObjectUpdate of a test says (class 1, no shape code).
pub(crate) struct TestUpdate {
    pub id: u64,
    pub state: msgs::ObjectState,
    pub pose: msgs::Sim3Pose,
    pub dims: msgs::Vec3,
    pub vertices: Vec<msgs::Vec3f>,
    pub triangles: Vec<u32>,
    pub observations: Option<Vec<u64>>,
    pub fit_revision: u32,
}

impl TestUpdate {
    /// The message's bytes.
    pub(crate) fn bytes(&self) -> Vec<u8> {
        let mut fbb = FlatBufferBuilder::new();
        let header = mapper_header(&mut fbb);
        let v = fbb.create_vector(&self.vertices);
        let t = fbb.create_vector(&self.triangles);
        let obs = self.observations.as_ref().map(|o| fbb.create_vector(o));
        let root = msgs::ObjectUpdate::create(
            &mut fbb,
            &msgs::ObjectUpdateArgs {
                header: Some(header),
                object_id: self.id,
                class_id: 1,
                state: self.state,
                pose: Some(&self.pose),
                dimensions: Some(&self.dims),
                code_w: None,
                mesh_vertices: Some(v),
                mesh_triangles: Some(t),
                observations: obs,
                fit_revision: self.fit_revision,
            },
        );
        fbb.finish(root, None);
        fbb.finished_data().to_vec()
    }
}
