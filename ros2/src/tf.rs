//! The camera's mount from `/tf_static`: a tree of the static transforms received
//! (`tf2_msgs/TFMessage`, each `child_frame_id` in `header.frame_id`), and the pose of the
//! camera frame in the base frame through their common ancestor.

use std::collections::HashMap;

use freespace_core::mount::{MountError, RigidTransform};

use crate::msg::TransformStamped;

/// Longest chain of frames followed (a cycle or a deeper tree is not a mount).
const MAX_DEPTH: usize = 64;

/// Frame ids without a leading `/` (tf2 strips it too).
fn frame(id: &str) -> &str {
    id.trim_start_matches('/')
}

/// Static transforms by child frame.
#[derive(Debug, Default, Clone)]
pub struct TfTree {
    parents: HashMap<String, (String, RigidTransform)>,
}

impl TfTree {
    /// Adds (or replaces) one transform; a NaN or a non-unit quaternion is an error and the
    /// transform is left out.
    pub fn insert(&mut self, t: &TransformStamped) -> Result<(), MountError> {
        let tr = &t.transform;
        let rigid = RigidTransform::new(
            [tr.translation.x, tr.translation.y, tr.translation.z],
            [tr.rotation.x, tr.rotation.y, tr.rotation.z, tr.rotation.w],
        )?;
        let (child, parent) = (frame(&t.child_frame_id), frame(&t.header.frame_id));
        if child.is_empty() || parent.is_empty() || child == parent {
            return Ok(());
        }
        self.parents.insert(child.to_string(), (parent.to_string(), rigid));
        Ok(())
    }

    /// Frames known.
    pub fn len(&self) -> usize {
        self.parents.len()
    }

    /// Whether no transform is known.
    pub fn is_empty(&self) -> bool {
        self.parents.is_empty()
    }

    /// `frame`'s ancestors with `frame`'s pose in each, nearest first (`frame` itself, identity).
    fn ancestors(&self, f: &str) -> Vec<(String, RigidTransform)> {
        let mut out = vec![(f.to_string(), RigidTransform::IDENTITY)];
        let mut cur = f.to_string();
        let mut pose = RigidTransform::IDENTITY;
        while let Some((parent, t)) = self.parents.get(&cur) {
            if out.len() > MAX_DEPTH || out.iter().any(|(n, _)| n == parent) {
                break;
            }
            pose = t.then(&pose);
            out.push((parent.clone(), pose));
            cur = parent.clone();
        }
        out
    }

    /// The pose of `child` in `parent` (`p_parent = T · p_child`), when both hang on one tree.
    pub fn lookup(&self, parent: &str, child: &str) -> Option<RigidTransform> {
        let (parent, child) = (frame(parent), frame(child));
        let up_child = self.ancestors(child);
        let up_parent = self.ancestors(parent);
        for (a, child_in_a) in &up_child {
            if let Some((_, parent_in_a)) = up_parent.iter().find(|(n, _)| n == a) {
                return Some(parent_in_a.inverse().then(child_in_a));
            }
        }
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::msg::{Header, Quaternion, Transform, Vector3};
    use freespace_core::mount::{Mount, MountSource};

    fn ts(parent: &str, child: &str, t: [f64; 3], q: [f64; 4]) -> TransformStamped {
        TransformStamped {
            header: Header { frame_id: parent.into(), ..Header::default() },
            child_frame_id: child.into(),
            transform: Transform {
                translation: Vector3 { x: t[0], y: t[1], z: t[2] },
                rotation: Quaternion { x: q[0], y: q[1], z: q[2], w: q[3] },
            },
        }
    }

    /// The usual chain base_footprint → base_link → camera_link → camera_color_optical_frame
    /// gives the mount the parameters describe.
    #[test]
    fn a_chain_gives_the_mount() {
        let want = Mount::from_parameters(0.55, 12.0, 0.0, MountSource::Parameters).unwrap();
        let mut tree = TfTree::default();
        // base_link 0.1 m above the footprint; the camera link 0.2 m ahead, 0.45 m above it,
        // pitched down 12° (about +y); the optical frame's standard rotation (x right, y down,
        // z forward from x forward, y left, z up): quaternion (-0.5, 0.5, -0.5, 0.5).
        tree.insert(&ts("base_footprint", "base_link", [0.0, 0.0, 0.1], [0.0, 0.0, 0.0, 1.0])).unwrap();
        let h = 12f64.to_radians() / 2.0;
        tree.insert(&ts("base_link", "camera_link", [0.2, 0.0, 0.45], [0.0, h.sin(), 0.0, h.cos()])).unwrap();
        tree.insert(&ts("/camera_link", "camera_color_optical_frame", [0.0; 3], [-0.5, 0.5, -0.5, 0.5])).unwrap();
        let t = tree.lookup("base_footprint", "camera_color_optical_frame").unwrap();
        let m = Mount::from_transform(t).unwrap();
        assert!((m.height_m() - 0.55).abs() < 1e-9, "{}", m.height_m());
        assert!((m.pitch_down_deg() - want.pitch_down_deg()).abs() < 1e-6, "{}", m.pitch_down_deg());
        assert!(m.roll_deg().abs() < 1e-6);
        assert!((t.translation_m[0] - 0.2).abs() < 1e-9);
        // Through a common ancestor: the base below the camera's root.
        let mut other = TfTree::default();
        other.insert(&ts("odom", "base_footprint", [1.0, 2.0, 0.0], [0.0, 0.0, 0.0, 1.0])).unwrap();
        other.insert(&ts("odom", "cam", [1.0, 2.0, 0.7], [-0.5, 0.5, -0.5, 0.5])).unwrap();
        let m = Mount::from_transform(other.lookup("base_footprint", "cam").unwrap()).unwrap();
        assert!((m.height_m() - 0.7).abs() < 1e-9 && m.pitch_down_deg().abs() < 1e-9);
        assert!(tree.lookup("base_footprint", "elsewhere").is_none());
    }

    #[test]
    fn bad_transforms_are_left_out() {
        let mut tree = TfTree::default();
        assert!(tree.insert(&ts("a", "b", [f64::NAN, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0])).is_err());
        assert!(tree.insert(&ts("a", "b", [0.0; 3], [0.0, 0.0, 0.0, 2.0])).is_err());
        assert!(tree.is_empty());
        // A cycle does not loop.
        tree.insert(&ts("a", "b", [0.0; 3], [0.0, 0.0, 0.0, 1.0])).unwrap();
        tree.insert(&ts("b", "a", [0.0; 3], [0.0, 0.0, 0.0, 1.0])).unwrap();
        assert!(tree.lookup("c", "a").is_none());
    }
}
