//! The robot as Foxglove draws it, from a state: each link an entity in its own frame
//! (`link_1` .. `link_n`), declared once and again every [`SCENE_REDECLARE_NS`] of simulated
//! time (so that a player that seeks finds it soon), then per state only the frames'
//! transforms and the effector forces as arrows.
//!
//! The frames are a chain, as the robot is: `link_i`'s origin is the rear end of link i (its
//! tail-side joint), x along the link. `link_1` (the tail) hangs from `world`; `link_{i+1}`
//! from `link_i`, at (2 l_i, 0) (constant: where the joint is) and turned by the joint angle
//! q_i = psi_{i+1} - psi_i. A state then costs four changing numbers for the tail and two (the
//! joint's rotation) per joint, instead of four per link: what makes recordings small, since
//! doubles do not compress. Link i's box sits at (l_i, 0) in its frame.
//!
//! Owns the drawing only: plain data in, encoded `foxglove.SceneUpdate` and
//! `foxglove.FrameTransforms` out. A recording (`writer`) and the Foxglove live server
//! (`crate::foxglove_live`) both draw with it, so that both show the same picture.

use std::sync::Arc;

use foxglove::messages as fg;
use usm_core::kinematics::LinkFrames;
use usm_core::model::Model;
use usm_proto::v1;
use usm_proto::Message as _;

/// How often the links' scene entities are declared again [ns of simulated time].
pub const SCENE_REDECLARE_NS: u64 = 1_000_000_000;
/// The shortest interval between two drawings in a recording [ns of simulated time]: 25 per
/// second of simulated time. Foxglove interpolates frame transforms between their times, so
/// the picture is the same as at the publication rate, for half the bytes at 50 Hz; the
/// states themselves are all recorded.
pub const RECORDING_DRAW_PERIOD_NS: u64 = 40_000_000;

/// The encoded messages of one state.
#[derive(Debug, Default)]
pub struct SceneMessages {
    /// `foxglove.SceneUpdate`, when there is something to (re)declare or draw.
    pub scene: Option<Vec<u8>>,
    /// `foxglove.FrameTransforms`: world -> each link.
    pub tf: Vec<u8>,
}

/// Draws one robot, state after state.
#[derive(Debug)]
pub struct SceneBuilder {
    model: Arc<Model>,
    frames: LinkFrames,
    /// Log time at which the links' entities were last declared.
    links_declared_ns: Option<u64>,
    /// Draw at most once per this many ns of log time (0: every state).
    min_period_ns: u64,
    last_drawn_ns: Option<u64>,
}

impl SceneBuilder {
    /// A builder that draws every state.
    pub fn new(model: Arc<Model>) -> Self {
        Self::every(model, 0)
    }

    /// A builder that draws at most once per `min_period_ns` of log time.
    pub fn every(model: Arc<Model>, min_period_ns: u64) -> Self {
        let n = model.link_count();
        Self { model, frames: LinkFrames::with_links(n), links_declared_ns: None, min_period_ns, last_drawn_ns: None }
    }

    /// Declare the links again with the next state (a new viewer, a seek).
    pub fn redeclare(&mut self) {
        self.links_declared_ns = None;
        self.last_drawn_ns = None;
    }

    /// The messages of state `s` at log time `log_ns`; `None` for a state of another robot
    /// or one too soon after the last drawn.
    pub fn draw(&mut self, s: &v1::State, log_ns: u64) -> Option<SceneMessages> {
        let n = self.model.link_count();
        if s.psi.len() != n {
            return None;
        }
        // A jump back in time (a reset) draws at once.
        if self.last_drawn_ns.is_some_and(|t| log_ns >= t && log_ns - t < self.min_period_ns) {
            return None;
        }
        self.last_drawn_ns = Some(log_ns);
        let p = s.p_cm.map_or([0.0; 2], |v| [v.x, v.y]);
        let zeros = vec![0.0; n];
        self.frames.update(&self.model, &s.psi, p, &zeros, [0.0; 2]);
        let stamp = fg::Timestamp::new(
            u32::try_from(log_ns / 1_000_000_000).unwrap_or(u32::MAX),
            u32::try_from(log_ns % 1_000_000_000).unwrap_or(0),
        );
        let yaw = |a: f64| fg::Quaternion { x: 0.0, y: 0.0, z: (a / 2.0).sin(), w: (a / 2.0).cos() };
        let point = |x: f64, y: f64| fg::Vector3 { x, y, z: 0.0 };
        let link_frame = |i: usize| format!("link_{}", i + 1);
        let mut entities = Vec::new();
        let due = self.links_declared_ns.is_none_or(|t| log_ns < t || log_ns - t >= SCENE_REDECLARE_NS);
        if due {
            self.links_declared_ns = Some(log_ns);
            for i in 0..n {
                let l = self.model.links[i].half_length_m;
                // Links are drawn as boxes 2 l long and l / 2 wide; the head (last link) in orange.
                let color = if i + 1 == n {
                    fg::Color { r: 1.0, g: 0.55, b: 0.1, a: 1.0 }
                } else {
                    fg::Color { r: 0.2, g: 0.5, b: 0.9, a: 1.0 }
                };
                entities.push(fg::SceneEntity {
                    timestamp: Some(stamp),
                    frame_id: link_frame(i),
                    id: link_frame(i),
                    frame_locked: true,
                    cubes: vec![fg::CubePrimitive {
                        pose: Some(fg::Pose { position: Some(point(l, 0.0)), orientation: Some(yaw(0.0)) }),
                        size: Some(fg::Vector3 { x: 2.0 * l, y: 0.5 * l, z: 0.5 * l }),
                        color: Some(color),
                    }],
                    ..Default::default()
                });
            }
        }
        // Effector forces as arrows from the link centre, 0.1 m per newton.
        let mut arrows = Vec::new();
        for (e, f) in self.model.effectors.iter().zip(&s.effector_forces) {
            if f.abs() < 1e-9 || e.link >= n {
                continue;
            }
            let [x, y] = self.frames.position_m[e.link];
            let dir = s.psi[e.link] + e.angle_rad + if *f < 0.0 { std::f64::consts::PI } else { 0.0 };
            let length = 0.1 * f.abs();
            arrows.push(fg::ArrowPrimitive {
                pose: Some(fg::Pose { position: Some(point(x, y)), orientation: Some(yaw(dir)) }),
                shaft_length: 0.8 * length,
                shaft_diameter: 0.01,
                head_length: 0.2 * length,
                head_diameter: 0.025,
                color: Some(fg::Color { r: 0.9, g: 0.1, b: 0.1, a: 1.0 }),
            });
        }
        if !self.model.effectors.is_empty() {
            // Replaced with every state (an empty list clears the arrows of zero forces).
            entities.push(fg::SceneEntity {
                timestamp: Some(stamp),
                frame_id: "world".into(),
                id: "forces".into(),
                arrows,
                ..Default::default()
            });
        }
        // Both are prost messages: encoding cannot fail.
        let scene = (!entities.is_empty()).then(|| fg::SceneUpdate { deletions: Vec::new(), entities }.encode_to_vec());
        let transforms = (0..n)
            .map(|i| {
                let (parent, translation, angle) = if i == 0 {
                    let l = self.model.links[0].half_length_m;
                    let [x, y] = self.frames.position_m[0];
                    let psi = s.psi[0];
                    ("world".to_owned(), point(x - l * psi.cos(), y - l * psi.sin()), psi)
                } else {
                    let l = self.model.links[i - 1].half_length_m;
                    (link_frame(i - 1), point(2.0 * l, 0.0), s.psi[i] - s.psi[i - 1])
                };
                fg::FrameTransform {
                    timestamp: Some(stamp),
                    parent_frame_id: parent,
                    child_frame_id: link_frame(i),
                    translation: Some(translation),
                    rotation: Some(yaw(angle)),
                }
            })
            .collect();
        let tf = fg::FrameTransforms { transforms }.encode_to_vec();
        Some(SceneMessages { scene, tf })
    }
}
