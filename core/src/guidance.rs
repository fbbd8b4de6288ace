//! Line-of-sight guidance on a straight-line path, eqs. (29)-(30).

/// A straight line through `through_m` with direction `angle_rad` (gamma).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LinePath {
    pub through_m: [f64; 2],
    pub angle_rad: f64,
}

/// What the guidance stage hands to the control law.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct GuidanceOutput {
    /// Signed distance of p_CM from the path, positive to the left of its direction [m].
    pub cross_track_m: f64,
    /// psi_ref of eq. (29) [rad].
    pub heading_ref_rad: f64,
    /// The "carrot": p_CM projected on the path plus lookahead along it [m].
    pub carrot_m: [f64; 2],
}

impl LinePath {
    /// Unit tangent (path direction).
    pub fn tangent(&self) -> [f64; 2] {
        let (s, c) = self.angle_rad.sin_cos();
        [c, s]
    }
}

/// LOS guidance (29): psi_ref = gamma - atan(e / Delta), e the cross-track error. The
/// paper states it for a path along the x axis (gamma = 0, e = p_y); this is the same law
/// in the path frame.
pub fn line_of_sight(path: &LinePath, lookahead_m: f64, p_cm: [f64; 2]) -> GuidanceOutput {
    let t = path.tangent();
    let left = [-t[1], t[0]];
    let d = [p_cm[0] - path.through_m[0], p_cm[1] - path.through_m[1]];
    let along = d[0] * t[0] + d[1] * t[1];
    let cross = d[0] * left[0] + d[1] * left[1];
    let s = along + lookahead_m;
    GuidanceOutput {
        cross_track_m: cross,
        heading_ref_rad: path.angle_rad - (cross / lookahead_m).atan(),
        carrot_m: [path.through_m[0] + s * t[0], path.through_m[1] + s * t[1]],
    }
}
