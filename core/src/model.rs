//! The robot description and everything precomputed from it.
//!
//! A [`Model`] is built once from a scenario and shared by `&`; a step never mutates it.

use crate::hydro::{FluidConstants, HydroCoeffs};
use crate::scenario::{LinksSpec, Scenario};

/// One rigid link.
#[derive(Debug, Clone, PartialEq)]
pub struct Link {
    /// l_i: HALF the link length [m].
    pub half_length_m: f64,
    /// m_i [kg]
    pub mass_kg: f64,
    /// j_i about the link centre [kg m^2].
    pub inertia_kgm2: f64,
    pub hydro: HydroCoeffs,
}

/// An additional effector (thruster) of eq. (13).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Effector {
    /// 0-based link index (the paper's k_j minus one).
    pub link: usize,
    /// alpha: force direction in the link frame [rad].
    pub angle_rad: f64,
    /// Symmetric saturation [N].
    pub max_force_n: Option<f64>,
}

/// The robot and its fluid. Links are 0-based here: index 0 is the paper's link 1 (tail).
#[derive(Debug, Clone, PartialEq)]
pub struct Model {
    pub links: Vec<Link>,
    pub effectors: Vec<Effector>,
    /// Constant current [V_x, V_y] in the global frame [m/s].
    pub current_mps: [f64; 2],
    /// m_t
    pub total_mass_kg: f64,
    /// m_i / m_t, the weights of the CM definition (1).
    pub mass_fraction: Vec<f64>,
    /// K = L A^T (D M^-1 D^T)^-1 D M^-1 of eq. (4), n x n row-major.
    pub k: Vec<f64>,
    /// V = L A^T (D M^-1 D^T)^-1 A L of eq. (21), n x n row-major.
    pub v: Vec<f64>,
}

impl Model {
    /// Build the model of a validated scenario.
    pub fn from_scenario(s: &Scenario) -> Self {
        let fluid = FluidConstants {
            density_kg_m3: s.fluid.density,
            cf: s.fluid.cf,
            cd: s.fluid.cd,
            ca: s.fluid.ca,
            cm: s.fluid.cm,
        };
        let mut links: Vec<Link> = match &s.links {
            LinksSpec::Uniform(u) => {
                (0..u.count).map(|_| make_link(u.length, u.mass, u.semi_axes, None, &fluid)).collect()
            }
            LinksSpec::PerLink(v) => v
                .iter()
                .map(|l| {
                    let mut link = make_link(l.length, l.mass, l.semi_axes, l.inertia, &fluid);
                    if let Some(o) = &l.hydro {
                        let h = &mut link.hydro;
                        if let Some(x) = o.ct {
                            h.ct = x;
                            h.ct_lin = x;
                        }
                        if let Some(x) = o.cn {
                            h.cn = x;
                            h.cn_lin = x;
                        }
                        if let Some(x) = o.mu {
                            h.mu = x;
                        }
                        if let Some(x) = o.lambda1 {
                            h.lambda1 = x;
                        }
                        if let Some(x) = o.lambda2 {
                            h.lambda2 = x;
                        }
                        if let Some(x) = o.lambda3 {
                            h.lambda3 = x;
                        }
                    }
                    link
                })
                .collect(),
        };
        if let Some([t, n]) = s.fluid.linear_drag {
            for l in &mut links {
                l.hydro.ct_lin = t;
                l.hydro.cn_lin = n;
            }
        }
        let effectors = s
            .effectors
            .iter()
            .map(|e| Effector { link: e.link - 1, angle_rad: e.angle, max_force_n: e.max_force })
            .collect();
        Self::new(links, effectors, s.fluid.current)
    }

    /// Build a model from its parts (links tail first). Needs at least two links.
    pub fn new(links: Vec<Link>, effectors: Vec<Effector>, current_mps: [f64; 2]) -> Self {
        let total_mass_kg: f64 = links.iter().map(|l| l.mass_kg).sum();
        let mass_fraction = links.iter().map(|l| l.mass_kg / total_mass_kg).collect();
        let (k, v) = k_and_v(&links);
        Self { links, effectors, current_mps, total_mass_kg, mass_fraction, k, v }
    }

    /// n, the number of links.
    pub fn link_count(&self) -> usize {
        self.links.len()
    }

    /// n - 1, the number of joints.
    pub fn joint_count(&self) -> usize {
        self.links.len() - 1
    }

    /// r, the number of effectors.
    pub fn effector_count(&self) -> usize {
        self.effectors.len()
    }

    /// K_{ij} of eq. (4).
    #[inline]
    pub fn k_at(&self, i: usize, j: usize) -> f64 {
        self.k[i * self.links.len() + j]
    }

    /// V_{ij} of eq. (21).
    #[inline]
    pub fn v_at(&self, i: usize, j: usize) -> f64 {
        self.v[i * self.links.len() + j]
    }
}

fn make_link(length_m: f64, mass_kg: f64, semi_axes: [f64; 2], inertia: Option<f64>, fluid: &FluidConstants) -> Link {
    let l = 0.5 * length_m;
    Link {
        half_length_m: l,
        mass_kg,
        // Uniform rod about its centre: m (2l)^2 / 12 = m l^2 / 3.
        inertia_kgm2: inertia.unwrap_or(mass_kg * l * l / 3.0),
        hydro: HydroCoeffs::for_link(l, semi_axes[0], semi_axes[1], fluid),
    }
}

/// K and V of eqs. (4) and (21) for non-uniform links.
///
/// D M^-1 D^T is tridiagonal SPD: solve it column by column with the Thomas algorithm
/// instead of forming its inverse. O(n^2), once per model.
fn k_and_v(links: &[Link]) -> (Vec<f64>, Vec<f64>) {
    let n = links.len();
    let nj = n - 1;
    let minv: Vec<f64> = links.iter().map(|l| 1.0 / l.mass_kg).collect();
    let l: Vec<f64> = links.iter().map(|l| l.half_length_m).collect();
    // (D M^-1 D^T)_{jj} = 1/m_j + 1/m_{j+1}, off-diagonal -1/m_{j+1}.
    let diag: Vec<f64> = (0..nj).map(|j| minv[j] + minv[j + 1]).collect();
    let off: Vec<f64> = (0..nj.saturating_sub(1)).map(|j| -minv[j + 1]).collect();
    let solve = |rhs: &mut [f64]| thomas(&diag, &off, rhs);

    // X = (D M^-1 D^T)^-1 D M^-1 (nj x n), then K = L A^T X.
    let mut x = vec![0.0; nj * n];
    let mut col = vec![0.0; nj];
    for c in 0..n {
        for (j, v) in col.iter_mut().enumerate() {
            // (D M^-1)_{j c} = minv_c (delta_{j c} - delta_{j+1, c})
            *v = if j == c {
                minv[c]
            } else if j + 1 == c {
                -minv[c]
            } else {
                0.0
            };
        }
        solve(&mut col);
        for j in 0..nj {
            x[j * n + c] = col[j];
        }
    }
    // Y = (D M^-1 D^T)^-1 A L (nj x n).
    let mut y = vec![0.0; nj * n];
    for c in 0..n {
        for (j, v) in col.iter_mut().enumerate() {
            *v = if j == c || j + 1 == c { l[c] } else { 0.0 };
        }
        solve(&mut col);
        for j in 0..nj {
            y[j * n + c] = col[j];
        }
    }
    // (L A^T Z)_{i c} = l_i (Z_{i-1, c} + Z_{i, c}), with out-of-range rows zero.
    let la_t = |z: &[f64]| {
        let mut out = vec![0.0; n * n];
        for i in 0..n {
            for c in 0..n {
                let mut s = 0.0;
                if i >= 1 {
                    s += z[(i - 1) * n + c];
                }
                if i < nj {
                    s += z[i * n + c];
                }
                out[i * n + c] = l[i] * s;
            }
        }
        out
    };
    (la_t(&x), la_t(&y))
}

/// Solve a symmetric tridiagonal system in place.
fn thomas(diag: &[f64], off: &[f64], rhs: &mut [f64]) {
    let m = diag.len();
    if m == 0 {
        return;
    }
    let mut c = vec![0.0; m];
    let mut d = diag[0];
    c[0] = if m > 1 { off[0] / d } else { 0.0 };
    rhs[0] /= d;
    for i in 1..m {
        d = diag[i] - off[i - 1] * c[i - 1];
        if i + 1 < m {
            c[i] = off[i] / d;
        }
        rhs[i] = (rhs[i] - off[i - 1] * rhs[i - 1]) / d;
    }
    for i in (0..m - 1).rev() {
        rhs[i] -= c[i] * rhs[i + 1];
    }
}
