//! Building the mapper's messages (generic over the builder's allocator, so the same code
//! builds in shared memory and, in tests, on the heap).

use nfslam_msgs::flatbuffers::{Allocator, FlatBufferBuilder, WIPOffset};
use nfslam_msgs::{
    CameraPose, CameraPoseArgs, Header, KeyframeUpdate, KeyframeUpdateArgs, MapUpdate,
    MapUpdateArgs, pose_from_se3,
};

use crate::mapper::{KeyframeOut, MapOut, PoseOut};

/// A CameraPose (no `pose` when the frame was not tracked).
pub fn camera_pose<'a, A: Allocator + 'a>(
    fbb: &mut FlatBufferBuilder<'a, A>,
    header: WIPOffset<Header<'a>>,
    p: &PoseOut,
) -> WIPOffset<CameraPose<'a>> {
    let pose = p.pose_wc.as_ref().map(pose_from_se3);
    CameraPose::create(
        fbb,
        &CameraPoseArgs {
            header: Some(header),
            pose: pose.as_ref(),
            state: p.state,
            is_keyframe: p.is_keyframe,
            tracked_points: p.tracked_points,
        },
    )
}

/// A KeyframeUpdate for a new keyframe.
pub fn keyframe_update<'a, A: Allocator + 'a>(
    fbb: &mut FlatBufferBuilder<'a, A>,
    header: WIPOffset<Header<'a>>,
    k: &KeyframeOut,
) -> WIPOffset<KeyframeUpdate<'a>> {
    let pose = pose_from_se3(&k.pose_wc);
    let covisible = fbb.create_vector(&k.covisible);
    let point_ids = fbb.create_vector(&k.point_ids);
    KeyframeUpdate::create(
        fbb,
        &KeyframeUpdateArgs {
            header: Some(header),
            keyframe_id: k.id,
            keyframe_frame_id: k.frame_id,
            pose: Some(&pose),
            covisible: Some(covisible),
            point_ids: Some(point_ids),
        },
    )
}

/// A MapUpdate with the changes since the previous one.
pub fn map_update<'a, A: Allocator + 'a>(
    fbb: &mut FlatBufferBuilder<'a, A>,
    header: WIPOffset<Header<'a>>,
    m: &MapOut,
) -> WIPOffset<MapUpdate<'a>> {
    let keyframes = fbb.create_vector(&m.keyframes);
    let points = fbb.create_vector(&m.points);
    let removed = fbb.create_vector(&m.removed_points);
    let removed_keyframes = fbb.create_vector(&m.removed_keyframes);
    MapUpdate::create(
        fbb,
        &MapUpdateArgs {
            header: Some(header),
            keyframes: Some(keyframes),
            points: Some(points),
            removed_points: Some(removed),
            loop_closed: m.loop_closed,
            removed_keyframes: Some(removed_keyframes),
        },
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mapper::Mapper;
    use nfslam_bus::{MessageMeta, build_header};
    use nfslam_msgs::{InputRef, TopicId, flatbuffers, se3_from_pose};

    fn finish<'a, T>(
        fbb: &mut FlatBufferBuilder<'a>,
        build: impl FnOnce(&mut FlatBufferBuilder<'a>, WIPOffset<Header<'a>>) -> WIPOffset<T>,
    ) -> Vec<u8> {
        let inputs = [InputRef::new(TopicId::FrameFeatures, 41)];
        let meta = MessageMeta {
            frame_id: 9,
            stamp_ns: 900,
            inputs: &inputs,
        };
        let h = build_header(fbb, "mapper", 3, &meta);
        let root = build(fbb, h);
        fbb.finish(root, None);
        fbb.finished_data().to_vec()
    }

    #[test]
    fn messages_decode_to_what_the_mapper_computed() {
        let mut mapper = Mapper::new();
        let mut last = None;
        for input in crate::mapper::tests::inputs(12) {
            let out = mapper.process(input).unwrap();
            if out.keyframe.is_some() {
                last = Some(out);
            }
        }
        let out = last.expect("a keyframe in 12 frames");
        let kf = out.keyframe.as_ref().unwrap();
        let map = out.map.as_ref().unwrap();

        let mut fbb = flatbuffers::FlatBufferBuilder::new();
        let bytes = finish(&mut fbb, |f, h| camera_pose(f, h, &out.pose));
        let cp = nfslam_msgs::root_as_camera_pose(&bytes).unwrap();
        let h = cp.header();
        assert_eq!((h.frame_id(), h.stamp_ns(), h.seq()), (9, 900, 3));
        assert_eq!(h.inputs().unwrap().get(0).seq(), 41);
        assert_eq!(cp.state(), out.pose.state);
        assert!(cp.is_keyframe());
        assert_eq!(cp.tracked_points(), out.pose.tracked_points);
        let back = se3_from_pose(cp.pose().unwrap());
        let p = out.pose.pose_wc.unwrap();
        assert!((back.to_homogeneous() - p.to_homogeneous()).norm() < 1e-12);

        let mut fbb = flatbuffers::FlatBufferBuilder::new();
        let bytes = finish(&mut fbb, |f, h| keyframe_update(f, h, kf));
        let ku = nfslam_msgs::root_as_keyframe_update(&bytes).unwrap();
        assert_eq!(ku.keyframe_id(), kf.id);
        assert_eq!(ku.keyframe_frame_id(), kf.frame_id);
        assert_eq!(
            ku.covisible().unwrap().iter().collect::<Vec<_>>(),
            kf.covisible
        );
        assert_eq!(
            ku.point_ids().unwrap().iter().collect::<Vec<_>>(),
            kf.point_ids
        );

        let mut fbb = flatbuffers::FlatBufferBuilder::new();
        let bytes = finish(&mut fbb, |f, h| map_update(f, h, map));
        let mu = nfslam_msgs::root_as_map_update(&bytes).unwrap();
        assert_eq!(
            mu.points().unwrap().iter().copied().collect::<Vec<_>>(),
            map.points
        );
        assert_eq!(
            mu.keyframes().unwrap().iter().copied().collect::<Vec<_>>(),
            map.keyframes
        );
        assert_eq!(
            mu.removed_points().unwrap().iter().collect::<Vec<_>>(),
            map.removed_points
        );
        assert_eq!(
            mu.removed_keyframes().unwrap().iter().collect::<Vec<_>>(),
            map.removed_keyframes
        );
        assert_eq!(mu.loop_closed(), map.loop_closed);

        // A frame that was not tracked carries no pose.
        let mut lost = out.pose.clone();
        lost.pose_wc = None;
        let mut fbb = flatbuffers::FlatBufferBuilder::new();
        let bytes = finish(&mut fbb, |f, h| camera_pose(f, h, &lost));
        assert!(
            nfslam_msgs::root_as_camera_pose(&bytes)
                .unwrap()
                .pose()
                .is_none()
        );
    }
}
