//! The camera's mount on the robot: the pose of the camera's optical frame in the robot's base
//! frame, from a transform (ROS `/tf_static`) or from height, pitch and roll parameters, and
//! what it says about the floor: the floor plane in camera coordinates, the ground frames a grid
//! lies in, and whether a plane fitted on one frame's depth agrees with it.
//!
//! **Frames.** Base frame: REP 103 (x forward, y left, z up), its origin on the floor (REP 120's
//! `base_footprint`), so the floor is `z = 0`. Camera optical frame: x right, y down, z forward
//! (the frame of [`crate::image::Intrinsics::back_project`]).
//!
//! A rigidly mounted camera's floor does not tilt 20° between frames: with a known mount a
//! fitted plane that disagrees with it beyond [`PlaneTolerance`] is rejected
//! ([`choose_ground`]); with an unknown mount the fits are smoothed over time
//! ([`PlaneSmoother`]).

use crate::geometry::{GroundFit, Plane};
use crate::grid::{GroundFrame, PlaneSource};
use crate::image::DepthScale;
use serde::Serialize;
use thiserror::Error;

/// How far a quaternion's norm may be from 1 (tf2's own bound for a normalised quaternion).
pub const QUATERNION_NORM_TOLERANCE: f64 = 0.01;

/// A transform that cannot be used.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum MountError {
    /// A NaN or infinite component.
    #[error("the transform has a non-finite component (translation {translation:?}, rotation {rotation:?})")]
    NonFinite {
        /// Translation, metres.
        translation: [f64; 3],
        /// Rotation quaternion `[x, y, z, w]`.
        rotation: [f64; 4],
    },
    /// A rotation quaternion whose norm is not 1.
    #[error("the rotation quaternion {rotation:?} has norm {norm:.4}, not 1 (±{QUATERNION_NORM_TOLERANCE})")]
    NotUnit {
        /// Rotation quaternion `[x, y, z, w]`.
        rotation: [f64; 4],
        /// Its norm.
        norm: f64,
    },
    /// The camera is not above the floor.
    #[error("the camera is {height_m:.3} m above the base frame's floor (z = 0); it must be above it (is the base frame on the floor, e.g. base_footprint?)")]
    NotAboveFloor {
        /// Height of the optical centre above `z = 0`, metres.
        height_m: f64,
    },
    /// A non-finite or non-positive height, or a non-finite angle, in the parameters.
    #[error("camera {what} must be finite (height: metres above the floor, more than 0; pitch and roll: degrees), got {value}")]
    BadParameter {
        /// `height`, `pitch` or `roll`.
        what: &'static str,
        /// Its value.
        value: f64,
    },
}

/// A rigid transform `p_parent = R · p_child + t` (a ROS `geometry_msgs/Transform` of the child
/// frame in the parent frame).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct RigidTransform {
    /// Translation `t`, metres.
    pub translation_m: [f64; 3],
    /// Rotation as a unit quaternion `[x, y, z, w]`.
    pub rotation: [f64; 4],
}

impl RigidTransform {
    /// The identity.
    pub const IDENTITY: Self = Self { translation_m: [0.0; 3], rotation: [0.0, 0.0, 0.0, 1.0] };

    /// A checked transform: every component finite and the quaternion of norm 1 within
    /// [`QUATERNION_NORM_TOLERANCE`] (then normalised exactly).
    pub fn new(translation_m: [f64; 3], rotation: [f64; 4]) -> Result<Self, MountError> {
        if translation_m.iter().chain(rotation.iter()).any(|v| !v.is_finite()) {
            return Err(MountError::NonFinite { translation: translation_m, rotation });
        }
        let norm = rotation.iter().map(|v| v * v).sum::<f64>().sqrt();
        if (norm - 1.0).abs() > QUATERNION_NORM_TOLERANCE {
            return Err(MountError::NotUnit { rotation, norm });
        }
        let q = rotation.map(|v| v / norm);
        Ok(Self { translation_m, rotation: q })
    }

    /// The rotation matrix, row-major.
    pub fn matrix(&self) -> [[f64; 3]; 3] {
        let [x, y, z, w] = self.rotation;
        [
            [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - z * w), 2.0 * (x * z + y * w)],
            [2.0 * (x * y + z * w), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - x * w)],
            [2.0 * (x * z - y * w), 2.0 * (y * z + x * w), 1.0 - 2.0 * (x * x + y * y)],
        ]
    }

    /// `R · v`.
    pub fn rotate(&self, v: [f64; 3]) -> [f64; 3] {
        let m = self.matrix();
        [0, 1, 2].map(|r| m[r][0] * v[0] + m[r][1] * v[1] + m[r][2] * v[2])
    }

    /// `R · p + t`.
    pub fn apply(&self, p: [f64; 3]) -> [f64; 3] {
        let r = self.rotate(p);
        [0, 1, 2].map(|i| r[i] + self.translation_m[i])
    }

    /// The inverse transform (parent in child).
    pub fn inverse(&self) -> Self {
        let [x, y, z, w] = self.rotation;
        let inv = Self { translation_m: [0.0; 3], rotation: [-x, -y, -z, w] };
        let t = inv.rotate(self.translation_m);
        Self { translation_m: [-t[0], -t[1], -t[2]], rotation: inv.rotation }
    }

    /// `self ∘ child`: the transform of `child`'s child frame in `self`'s parent frame.
    pub fn then(&self, child: &Self) -> Self {
        let (a, b) = (self.rotation, child.rotation);
        let q = [
            a[3] * b[0] + a[0] * b[3] + a[1] * b[2] - a[2] * b[1],
            a[3] * b[1] - a[0] * b[2] + a[1] * b[3] + a[2] * b[0],
            a[3] * b[2] + a[0] * b[1] - a[1] * b[0] + a[2] * b[3],
            a[3] * b[3] - a[0] * b[0] - a[1] * b[1] - a[2] * b[2],
        ];
        let n = q.iter().map(|v| v * v).sum::<f64>().sqrt().max(1e-300);
        Self { translation_m: self.apply(child.translation_m), rotation: q.map(|v| v / n) }
    }

    /// The rotation whose matrix columns are `cols` (orthonormal, right-handed).
    fn from_columns(cols: [[f64; 3]; 3], translation_m: [f64; 3]) -> Self {
        let m = |r: usize, c: usize| cols[c][r];
        let tr = m(0, 0) + m(1, 1) + m(2, 2);
        let q = if tr > 0.0 {
            let s = (tr + 1.0).sqrt() * 2.0;
            [(m(2, 1) - m(1, 2)) / s, (m(0, 2) - m(2, 0)) / s, (m(1, 0) - m(0, 1)) / s, 0.25 * s]
        } else if m(0, 0) > m(1, 1) && m(0, 0) > m(2, 2) {
            let s = (1.0 + m(0, 0) - m(1, 1) - m(2, 2)).sqrt() * 2.0;
            [0.25 * s, (m(0, 1) + m(1, 0)) / s, (m(0, 2) + m(2, 0)) / s, (m(2, 1) - m(1, 2)) / s]
        } else if m(1, 1) > m(2, 2) {
            let s = (1.0 + m(1, 1) - m(0, 0) - m(2, 2)).sqrt() * 2.0;
            [(m(0, 1) + m(1, 0)) / s, 0.25 * s, (m(1, 2) + m(2, 1)) / s, (m(0, 2) - m(2, 0)) / s]
        } else {
            let s = (1.0 + m(2, 2) - m(0, 0) - m(1, 1)).sqrt() * 2.0;
            [(m(0, 2) + m(2, 0)) / s, (m(1, 2) + m(2, 1)) / s, 0.25 * s, (m(1, 0) - m(0, 1)) / s]
        };
        let n = q.iter().map(|v| v * v).sum::<f64>().sqrt().max(1e-300);
        Self { translation_m, rotation: q.map(|v| v / n) }
    }
}

/// Where a [`Mount`] came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum MountSource {
    /// A transform (ROS `/tf_static`): known.
    Transform,
    /// `camera_height` / `camera_pitch` / `camera_roll` given by the user: known.
    Parameters,
    /// The defaults (0.6 m, level): a guess; fitted planes are smoothed, not checked.
    Assumed,
}

/// The camera optical frame's pose in the robot's base frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Mount {
    /// `p_base = camera_in_base · p_camera`.
    pub camera_in_base: RigidTransform,
    /// Where it came from.
    pub source: MountSource,
}

fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn f32s(v: [f64; 3]) -> [f32; 3] {
    v.map(|x| x as f32)
}

impl Mount {
    /// A camera `height_m` above the base origin, its optical axis along the base's x pitched
    /// down by `pitch_down_deg` and rolled by `roll_deg` about the optical axis (positive: the
    /// image's right side down). `source` says whether the user gave these values.
    pub fn from_parameters(height_m: f64, pitch_down_deg: f64, roll_deg: f64, source: MountSource) -> Result<Self, MountError> {
        if !(height_m.is_finite() && height_m > 0.0) {
            return Err(MountError::BadParameter { what: "height", value: height_m });
        }
        for (what, value) in [("pitch", pitch_down_deg), ("roll", roll_deg)] {
            if !value.is_finite() {
                return Err(MountError::BadParameter { what, value });
            }
        }
        let (sp, cp) = pitch_down_deg.to_radians().sin_cos();
        let (sr, cr) = roll_deg.to_radians().sin_cos();
        // The optical axes in base coordinates: level camera x = −y_base, y = −z_base,
        // z = x_base; pitched down about the base's y axis, then rolled about the optical axis.
        let fwd = [cp, 0.0, -sp];
        let right0 = [0.0, -1.0, 0.0];
        let down0 = [-sp, 0.0, -cp];
        let right = [0, 1, 2].map(|i| cr * right0[i] + sr * down0[i]);
        let down = [0, 1, 2].map(|i| -sr * right0[i] + cr * down0[i]);
        let t = RigidTransform::from_columns([right, down, fwd], [0.0, 0.0, height_m]);
        Ok(Self { camera_in_base: t, source })
    }

    /// The mount a transform gives (the camera optical frame in a base frame on the floor).
    pub fn from_transform(camera_in_base: RigidTransform) -> Result<Self, MountError> {
        let t = RigidTransform::new(camera_in_base.translation_m, camera_in_base.rotation)?;
        if !(t.translation_m[2] > 0.0) {
            return Err(MountError::NotAboveFloor { height_m: t.translation_m[2] });
        }
        Ok(Self { camera_in_base: t, source: MountSource::Transform })
    }

    /// Whether the mount was given (a transform or the user's parameters), not assumed.
    pub fn is_known(&self) -> bool {
        self.source != MountSource::Assumed
    }

    /// Height of the optical centre above the floor, metres.
    pub fn height_m(&self) -> f64 {
        self.camera_in_base.translation_m[2]
    }

    /// The floor's up normal in camera coordinates.
    pub fn up_in_camera(&self) -> [f64; 3] {
        self.camera_in_base.inverse().rotate([0.0, 0.0, 1.0])
    }

    /// Downward pitch of the optical axis, degrees.
    pub fn pitch_down_deg(&self) -> f64 {
        (-self.up_in_camera()[2]).clamp(-1.0, 1.0).asin().to_degrees()
    }

    /// Roll about the optical axis, degrees (positive: the image's right side down).
    pub fn roll_deg(&self) -> f64 {
        let n = self.up_in_camera();
        (-n[0]).atan2(-n[1]).to_degrees()
    }

    /// The floor in camera coordinates (metres; `n · p + d` is the height above it).
    pub fn floor_plane(&self) -> Plane {
        Plane { normal: f32s(self.up_in_camera()), d: self.height_m() as f32 }
    }

    /// The camera's ground frame (origin at the camera's foot, x the optical axis on the floor;
    /// the frame of [`GroundFrame::from_plane`]) on this mount's floor.
    pub fn foot_frame(&self) -> Option<GroundFrame> {
        GroundFrame::from_plane(&self.floor_plane(), 1.0, PlaneSource::Mount)
    }

    /// The robot's base frame as a ground frame in camera coordinates: origin the base origin
    /// (under the base), axes the base's x (forward), y (left), z (up). A grid in this frame is
    /// what a local costmap or a planner takes.
    pub fn base_ground_frame(&self) -> GroundFrame {
        let inv = self.camera_in_base.inverse();
        GroundFrame {
            origin: f32s(inv.translation_m),
            x: f32s(inv.rotate([1.0, 0.0, 0.0])),
            y: f32s(inv.rotate([0.0, 1.0, 0.0])),
            z: f32s(inv.rotate([0.0, 0.0, 1.0])),
            camera_height_m: self.height_m() as f32,
            metres_per_depth_unit: 1.0,
            source: PlaneSource::Mount,
        }
    }

    /// Angle between a plane's normal (camera coordinates) and this mount's floor normal,
    /// degrees.
    pub fn angle_to_deg(&self, plane: &Plane) -> f64 {
        angle_deg(self.up_in_camera(), plane.normal.map(f64::from))
    }
}

fn angle_deg(a: [f64; 3], b: [f64; 3]) -> f64 {
    let (na, nb) = (dot(a, a).sqrt(), dot(b, b).sqrt());
    if na == 0.0 || nb == 0.0 {
        return 180.0;
    }
    (dot(a, b) / (na * nb)).clamp(-1.0, 1.0).acos().to_degrees()
}

/// How far a fitted plane may be from a known mount's floor.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, serde::Deserialize)]
#[serde(default)]
pub struct PlaneTolerance {
    /// Largest angle between the fitted normal and the mount's, degrees. Default 8: a ramp of
    /// the ADA's 1:12 slope is 4.8°, a robot pitching while braking 1–2°, and a plane fitted on
    /// monocular depth is off by a few degrees more.
    pub max_angle_deg: f64,
    /// Largest difference between the fitted camera height and the mount's, as a fraction of
    /// the mount's (metric depth only: relative depth has no height). Default 0.25.
    pub max_height_fraction: f64,
}

impl Default for PlaneTolerance {
    fn default() -> Self {
        Self { max_angle_deg: 8.0, max_height_fraction: 0.25 }
    }
}

/// Smooths fitted planes over time when the mount is unknown: the normal's exponential moving
/// average, with fits far from it (after a warm-up) rejected.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PlaneSmoother {
    /// Weight of a new fit (default 0.2: about the last five frames).
    pub alpha: f64,
    /// A fit further than this from the average is rejected once warm, degrees (default 15).
    pub gate_deg: f64,
    /// Fits accepted before the gate applies (default 3).
    pub warm_up: u32,
    normal: Option<[f64; 3]>,
    accepted: u32,
}

impl Default for PlaneSmoother {
    fn default() -> Self {
        Self { alpha: 0.2, gate_deg: 15.0, warm_up: 3, normal: None, accepted: 0 }
    }
}

impl PlaneSmoother {
    /// Takes one frame's fitted normal; returns the smoothed normal, or `None` when the fit was
    /// rejected by the gate (the average is unchanged).
    pub fn update(&mut self, normal: [f32; 3]) -> Option<[f32; 3]> {
        let n = normal.map(f64::from);
        let len = dot(n, n).sqrt();
        if !(len.is_finite() && len > 0.0) {
            return None;
        }
        let n = n.map(|v| v / len);
        let next = match self.normal {
            None => n,
            Some(avg) => {
                if self.accepted >= self.warm_up && angle_deg(avg, n) > self.gate_deg {
                    return None;
                }
                let m = [0, 1, 2].map(|i| (1.0 - self.alpha) * avg[i] + self.alpha * n[i]);
                let l = dot(m, m).sqrt().max(1e-12);
                m.map(|v| v / l)
            }
        };
        self.normal = Some(next);
        self.accepted += 1;
        Some(f32s(next))
    }

    /// The smoothed normal so far.
    pub fn normal(&self) -> Option<[f32; 3]> {
        self.normal.map(f32s)
    }
}

/// What [`choose_ground`] did with a frame's fitted plane.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(rename_all = "snake_case", tag = "decision")]
pub enum PlaneDecision {
    /// The fit agreed with the known mount (or the mount is unknown) and was used.
    Fitted,
    /// The mount is unknown: the fit was smoothed with the previous frames'.
    Smoothed,
    /// The fit disagreed with the known mount and was rejected; the mount's floor was used.
    Rejected {
        /// Angle between the fit and the mount, degrees.
        angle_deg: f64,
        /// Fitted height over the mount's (metric depth), if that was checked.
        height_ratio: Option<f64>,
    },
    /// The unknown mount's smoother rejected the fit as an outlier; its average was used.
    Outlier,
    /// No plane was fitted (no depth, too little floor): the mount's floor.
    NoFit,
}

/// The ground frame of one frame: the labeller's fitted plane checked against (known mount) or
/// smoothed with (unknown mount, `smoother`) the mount, else the mount's own floor. On relative
/// depth the fitted plane's offset sets the scale so that the camera stands at the mount's
/// height. `None` only when no frame can be built (a degenerate plane and mount).
pub fn choose_ground(
    fit: Option<&GroundFit>,
    depth_scale: Option<DepthScale>,
    mount: &Mount,
    tolerance: &PlaneTolerance,
    smoother: Option<&mut PlaneSmoother>,
) -> Option<(GroundFrame, PlaneDecision)> {
    let h = mount.height_m();
    let usable = fit.filter(|f| f.plane.d.is_finite() && f.plane.d > 0.0).zip(depth_scale);
    let Some((f, scale)) = usable else {
        return mount.foot_frame().map(|g| (g, PlaneDecision::NoFit));
    };
    let (source, metres_per_unit) = match scale {
        DepthScale::Metric => (PlaneSource::FittedMetric, 1.0),
        DepthScale::Relative => (PlaneSource::FittedRelative, (h / f.plane.d as f64) as f32),
    };
    if mount.is_known() {
        let angle = mount.angle_to_deg(&f.plane);
        let height_ratio = (scale == DepthScale::Metric).then(|| f.plane.d as f64 / h);
        let height_ok = height_ratio.is_none_or(|r| (r - 1.0).abs() <= tolerance.max_height_fraction);
        if angle > tolerance.max_angle_deg || !height_ok {
            return mount.foot_frame().map(|g| (g, PlaneDecision::Rejected { angle_deg: angle, height_ratio }));
        }
        return GroundFrame::from_plane(&f.plane, metres_per_unit, source).map(|g| (g, PlaneDecision::Fitted));
    }
    match smoother {
        None => GroundFrame::from_plane(&f.plane, metres_per_unit, source).map(|g| (g, PlaneDecision::Fitted)),
        Some(s) => {
            let (normal, decision) = match s.update(f.plane.normal) {
                Some(n) => (n, PlaneDecision::Smoothed),
                None => match s.normal() {
                    Some(n) => (n, PlaneDecision::Outlier),
                    None => return mount.foot_frame().map(|g| (g, PlaneDecision::NoFit)),
                },
            };
            let plane = Plane { normal, d: f.plane.d };
            GroundFrame::from_plane(&plane, metres_per_unit, source).map(|g| (g, decision))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::{render, SceneParams};

    fn close(a: [f64; 3], b: [f64; 3], tol: f64) -> bool {
        (0..3).all(|i| (a[i] - b[i]).abs() <= tol)
    }

    #[test]
    fn parameters_give_the_scenes_floor() {
        for (h, pitch, roll) in [(0.6, 10.0, 0.0), (0.45, 25.0, 0.0), (1.2, -5.0, 3.0), (0.3, 0.0, -7.0)] {
            let m = Mount::from_parameters(h, pitch, roll, MountSource::Parameters).unwrap();
            assert!((m.height_m() - h).abs() < 1e-12);
            assert!((m.pitch_down_deg() - pitch).abs() < 1e-9, "{} vs {pitch}", m.pitch_down_deg());
            assert!((m.roll_deg() - roll).abs() < 1e-9, "{} vs {roll}", m.roll_deg());
            if roll == 0.0 {
                // The procedural scenes' own floor plane for that camera.
                let s = render(&SceneParams { width: 32, height: 24, camera_height_m: h as f32, pitch_down_deg: pitch as f32, ..SceneParams::default() });
                let (n, d) = s.floor_plane_camera();
                let p = m.floor_plane();
                assert!(close(p.normal.map(f64::from), n.map(f64::from), 1e-6), "{:?} vs {n:?}", p.normal);
                assert!((p.d - d).abs() < 1e-6);
            }
        }
    }

    #[test]
    fn floor_points_are_at_zero_height_in_the_base_frame() {
        let m = Mount::from_parameters(0.7, 15.0, 4.0, MountSource::Parameters).unwrap();
        let plane = m.floor_plane();
        // A camera-frame point on the floor plane: along a ray through the lower image.
        for ray in [[0.1f64, 0.4, 1.0], [-0.3, 0.2, 1.0], [0.0, 0.6, 1.0]] {
            let n = plane.normal.map(f64::from);
            let t = -(plane.d as f64) / dot(n, ray);
            assert!(t > 0.0);
            let p = ray.map(|v| v * t);
            let b = m.camera_in_base.apply(p);
            assert!(b[2].abs() < 1e-6, "base z {}", b[2]); // the plane is f32
            // The base ground frame maps it back.
            let g = m.base_ground_frame();
            let q = g.from_camera(p.map(|v| v as f32));
            assert!((q[0] as f64 - b[0]).abs() < 1e-4 && (q[1] as f64 - b[1]).abs() < 1e-4 && q[2].abs() < 1e-4);
        }
    }

    #[test]
    fn transforms_compose_and_invert() {
        let a = RigidTransform::new([0.2, -0.1, 0.5], [0.0, 0.0, (0.3f64).sin(), (0.3f64).cos()]).unwrap();
        let b = RigidTransform::new([0.05, 0.0, 0.1], [(0.2f64).sin(), 0.0, 0.0, (0.2f64).cos()]).unwrap();
        let p = [0.3, 0.7, -0.2];
        let ab = a.then(&b);
        assert!(close(ab.apply(p), a.apply(b.apply(p)), 1e-12));
        assert!(close(a.inverse().apply(a.apply(p)), p, 1e-12));
        assert!(close(a.then(&a.inverse()).apply(p), p, 1e-12));
    }

    #[test]
    fn bad_transforms_and_parameters_are_errors() {
        assert!(matches!(RigidTransform::new([f64::NAN, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]), Err(MountError::NonFinite { .. })));
        assert!(matches!(RigidTransform::new([0.0; 3], [0.0, 0.0, 0.0, 1.5]), Err(MountError::NotUnit { .. })));
        assert!(matches!(RigidTransform::new([0.0; 3], [0.0; 4]), Err(MountError::NotUnit { .. })));
        // Slightly off unit is accepted and normalised.
        let t = RigidTransform::new([0.0; 3], [0.0, 0.0, 0.0, 1.005]).unwrap();
        assert_eq!(t.rotation, [0.0, 0.0, 0.0, 1.0]);
        let below = RigidTransform::new([0.0, 0.0, -0.2], [0.0, 0.0, 0.0, 1.0]).unwrap();
        assert!(matches!(Mount::from_transform(below), Err(MountError::NotAboveFloor { .. })));
        assert!(Mount::from_parameters(0.0, 0.0, 0.0, MountSource::Parameters).is_err());
        assert!(Mount::from_parameters(0.5, f64::INFINITY, 0.0, MountSource::Parameters).is_err());
        let e = Mount::from_parameters(-1.0, 0.0, 0.0, MountSource::Parameters).unwrap_err().to_string();
        assert!(e.contains("height") && e.contains("metres"), "{e}");
    }

    fn fit(normal: [f32; 3], d: f32) -> GroundFit {
        GroundFit { plane: Plane { normal, d }, camera_height_m: d, support: 0.5 }
    }

    fn tilted(pitch_deg: f64) -> [f32; 3] {
        let (s, c) = pitch_deg.to_radians().sin_cos();
        [0.0, -c as f32, -s as f32]
    }

    #[test]
    fn a_known_mount_rejects_a_plane_that_disagrees() {
        let m = Mount::from_parameters(0.6, 10.0, 0.0, MountSource::Parameters).unwrap();
        let tol = PlaneTolerance::default();
        let (g, d) = choose_ground(Some(&fit(tilted(13.0), 0.62)), Some(DepthScale::Metric), &m, &tol, None).unwrap();
        assert_eq!(d, PlaneDecision::Fitted);
        assert_eq!(g.source, PlaneSource::FittedMetric);
        let (g, d) = choose_ground(Some(&fit(tilted(30.0), 0.6)), Some(DepthScale::Metric), &m, &tol, None).unwrap();
        assert!(matches!(d, PlaneDecision::Rejected { angle_deg, .. } if (angle_deg - 20.0).abs() < 1e-3), "{d:?}");
        assert_eq!(g.source, PlaneSource::Mount);
        assert!((g.camera_height_m - 0.6).abs() < 1e-6);
        // Metric height off by half: rejected; on relative depth the height sets the scale.
        let (_, d) = choose_ground(Some(&fit(tilted(10.0), 0.3)), Some(DepthScale::Metric), &m, &tol, None).unwrap();
        assert!(matches!(d, PlaneDecision::Rejected { height_ratio: Some(r), .. } if (r - 0.5).abs() < 1e-6));
        let (g, d) = choose_ground(Some(&fit(tilted(10.0), 2.0)), Some(DepthScale::Relative), &m, &tol, None).unwrap();
        assert_eq!(d, PlaneDecision::Fitted);
        assert!((g.metres_per_depth_unit - 0.3).abs() < 1e-6 && (g.camera_height_m - 0.6).abs() < 1e-5);
        let (g, d) = choose_ground(None, None, &m, &tol, None).unwrap();
        assert_eq!((d, g.source), (PlaneDecision::NoFit, PlaneSource::Mount));
    }

    #[test]
    fn an_unknown_mount_smooths_and_gates_fits() {
        let m = Mount::from_parameters(0.6, 0.0, 0.0, MountSource::Assumed).unwrap();
        let tol = PlaneTolerance::default();
        let mut s = PlaneSmoother::default();
        for p in [10.0, 12.0, 8.0, 11.0] {
            let (_, d) = choose_ground(Some(&fit(tilted(p), 1.0)), Some(DepthScale::Relative), &m, &tol, Some(&mut s)).unwrap();
            assert_eq!(d, PlaneDecision::Smoothed);
        }
        // A 30° fit after the warm-up is an outlier; the average (about 10°) is used.
        let (g, d) = choose_ground(Some(&fit(tilted(30.0), 1.0)), Some(DepthScale::Relative), &m, &tol, Some(&mut s)).unwrap();
        assert_eq!(d, PlaneDecision::Outlier);
        let pitch = (-g.z[2] as f64).asin().to_degrees();
        assert!((pitch - 10.0).abs() < 2.0, "{pitch}");
        // A moderate change is followed, slowly.
        let (g, _) = choose_ground(Some(&fit(tilted(14.0), 1.0)), Some(DepthScale::Relative), &m, &tol, Some(&mut s)).unwrap();
        let p2 = (-g.z[2] as f64).asin().to_degrees();
        assert!(p2 > pitch && p2 < 14.0, "{p2}");
    }
}
