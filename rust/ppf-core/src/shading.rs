//! Image formation for the simulator: radiance from a point light (Lambert plus a
//! Blinn-Phong highlight, cast shadows) and the 2D camera's sensor (shot noise, read noise,
//! gain, 8-bit quantisation). The scene geometry comes from [`crate::raycast`].

use crate::error::{invalid, Result};
use crate::geometry::{dot, is_finite, norm, sub, Vec3};
use crate::raycast::RayScene;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal, Poisson, StandardNormal};
use rayon::prelude::*;

/// Shot noise is drawn from the Poisson law below this many electrons, from its normal
/// approximation above (setting up a Poisson sampler per pixel costs more than the sample).
const EXACT_POISSON_BELOW: f64 = 64.0;

/// Lambertian albedo plus a Blinn-Phong specular lobe.
#[derive(Clone, Copy, Debug)]
pub struct Material {
    pub albedo: f32,
    pub specular: f32,
    pub shininess: f32,
}

/// What a camera sees: per pixel the surface point (non-finite = nothing there), its unit
/// normal facing the camera, the unit ray direction from the camera, and a material index.
pub struct Surface<'a> {
    pub points: &'a [Vec3],
    pub normals: &'a [Vec3],
    pub view_dirs: &'a [Vec3],
    pub material: &'a [u32],
    pub materials: &'a [Material],
}

impl Surface<'_> {
    fn check(&self) -> Result<()> {
        let n = self.points.len();
        for (name, len) in [
            ("normals", self.normals.len()),
            ("view_dirs", self.view_dirs.len()),
            ("material", self.material.len()),
        ] {
            if len != n {
                return Err(invalid(
                    name,
                    format!("needs one entry per point: {n} points, {len} entries"),
                ));
            }
        }
        if let Some(i) = self
            .material
            .iter()
            .position(|&m| m as usize >= self.materials.len())
        {
            return Err(invalid(
                "material",
                format!(
                    "entry {i} is {} but there are {} materials",
                    self.material[i],
                    self.materials.len()
                ),
            ));
        }
        Ok(())
    }
}

/// A point light: its position and the irradiance it gives per unit of power on a surface
/// facing it at `reference_distance` (falls off with the inverse square of the distance).
pub struct PointLight {
    pub position: Vec3,
    pub reference_distance: f32,
    pub irradiance_per_unit: f32,
}

/// Radiance towards the camera at each surface point for one unit of the light's power:
/// `albedo * E + specular * E * max(n . h, 0)^shininess`, zero in cast or attached shadow.
/// Shadow rays ignore the last `own_surface_tolerance` (scene units) before the point.
pub fn point_light_radiance(
    scene: &RayScene,
    light: &PointLight,
    surface: &Surface<'_>,
    own_surface_tolerance: f32,
) -> Result<Vec<f32>> {
    surface.check()?;
    if !is_finite(light.position) {
        return Err(invalid("light", "position must be finite"));
    }
    // Irradiance and highlight before shadows; points facing away get none and cast no ray.
    let unshadowed: Vec<f32> = (0..surface.points.len())
        .into_par_iter()
        .map(|i| {
            let p = surface.points[i];
            if !is_finite(p) {
                return 0.0;
            }
            let to_light = sub(light.position, p);
            let r = norm(to_light);
            let n = surface.normals[i];
            let cos = if r > 0.0 { dot(n, to_light) / r } else { 0.0 };
            if cos.is_nan() || cos <= 0.0 {
                return 0.0;
            }
            let m = surface.materials[surface.material[i] as usize];
            let u = to_light.map(|c| c / r);
            let e = cos * (light.reference_distance / r).powi(2) * light.irradiance_per_unit;
            let v = surface.view_dirs[i];
            let half = [u[0] - v[0], u[1] - v[1], u[2] - v[2]];
            let hn = norm(half);
            let highlight = if hn > 0.0 && m.specular > 0.0 {
                (dot(n, half) / hn).max(0.0).powf(m.shininess)
            } else {
                0.0
            };
            m.albedo * e + m.specular * e * highlight
        })
        .collect();
    let lit: Vec<usize> = (0..unshadowed.len())
        .into_par_iter()
        .filter(|&i| unshadowed[i] > 0.0)
        .collect();
    let targets: Vec<Vec3> = lit.par_iter().map(|&i| surface.points[i]).collect();
    let shadowed = scene.occluded_from_point(light.position, &targets, own_surface_tolerance)?;
    let mut radiance = unshadowed;
    for (&i, &s) in lit.iter().zip(&shadowed) {
        if s {
            radiance[i] = 0.0;
        }
    }
    Ok(radiance)
}

/// The camera's exposure: electrons per unit radiance, read noise (electrons), gain (DN per
/// electron).
pub struct Exposure {
    pub electrons_per_unit: f32,
    pub read_noise_electrons: f32,
    pub gain: f32,
}

/// 8-bit image of a radiance image (row-major, `width` per row): Poisson shot noise, Gaussian
/// read noise, gain, rounding and clipping. Each row draws from its own stream of `seed`, so
/// the bytes do not depend on the thread count.
pub fn expose(radiance: &[f32], width: usize, exposure: &Exposure, seed: u64) -> Result<Vec<u8>> {
    if width == 0 || !radiance.len().is_multiple_of(width) {
        return Err(invalid(
            "radiance",
            format!(
                "{} values do not make rows of width {width}",
                radiance.len()
            ),
        ));
    }
    let positive = |v: f32| v > 0.0 && v.is_finite();
    if !positive(exposure.electrons_per_unit)
        || !positive(exposure.gain)
        || exposure.read_noise_electrons.is_nan()
        || exposure.read_noise_electrons < 0.0
    {
        return Err(invalid(
            "exposure",
            "electrons per unit and gain must be > 0, read noise >= 0",
        ));
    }
    let read = Normal::new(0.0f64, exposure.read_noise_electrons as f64)
        .map_err(|e| invalid("exposure", e.to_string()))?;
    let mut out = vec![0u8; radiance.len()];
    out.par_chunks_mut(width)
        .zip(radiance.par_chunks(width))
        .enumerate()
        .for_each(|(row, (dst, src))| {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            rng.set_stream(row as u64);
            for (o, &r) in dst.iter_mut().zip(src) {
                let mean = (r.max(0.0) * exposure.electrons_per_unit) as f64;
                let electrons = if !(mean > 0.0 && mean.is_finite()) {
                    0.0
                } else if mean < EXACT_POISSON_BELOW {
                    Poisson::new(mean)
                        .map(|p| p.sample(&mut rng))
                        .unwrap_or(mean)
                } else {
                    // Normal approximation of the Poisson count: its skew (1 / sqrt(mean))
                    // is below 0.125 here and the gain's quantisation step is ~12 electrons.
                    let z: f64 = StandardNormal.sample(&mut rng);
                    mean + mean.sqrt() * z
                };
                let noisy = electrons + read.sample(&mut rng);
                *o = (noisy * exposure.gain as f64).round().clamp(0.0, 255.0) as u8;
            }
        });
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn floor_with_blocker() -> RayScene {
        // Floor z = 0 over [-10, 10]^2 and a small square at z = 5 above the origin.
        let v = vec![
            [-10.0, -10.0, 0.0],
            [10.0, -10.0, 0.0],
            [10.0, 10.0, 0.0],
            [-10.0, 10.0, 0.0],
            [-1.0, -1.0, 5.0],
            [1.0, -1.0, 5.0],
            [1.0, 1.0, 5.0],
            [-1.0, 1.0, 5.0],
        ];
        let f = vec![[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]];
        RayScene::new(&v, &f, vec![0, 0, 1, 1]).unwrap()
    }

    #[test]
    fn lambert_falls_off_with_distance_and_the_blocker_casts_a_shadow() {
        let scene = floor_with_blocker();
        let pts = [
            [0.0, 0.0, 0.0],
            [5.0, 0.0, 0.0],
            [0.0, 0.0, 5.0],
            [f32::NAN; 3],
        ];
        let up = [[0.0, 0.0, 1.0]; 4];
        let down = [[0.0, 0.0, -1.0]; 4];
        let matte = Material {
            albedo: 0.5,
            specular: 0.0,
            shininess: 1.0,
        };
        let s = Surface {
            points: &pts,
            normals: &up,
            view_dirs: &down,
            material: &[0; 4],
            materials: &[matte],
        };
        let light = PointLight {
            position: [0.0, 0.0, 10.0],
            reference_distance: 10.0,
            irradiance_per_unit: 1.0,
        };
        let r = point_light_radiance(&scene, &light, &s, 0.05).unwrap();
        assert_eq!(r[0], 0.0, "under the blocker");
        let d2 = 125.0f32; // 5^2 + 10^2
        let expect = 0.5 * (10.0 / d2.sqrt()) * (100.0 / d2);
        assert!((r[1] - expect).abs() < 1e-5, "{} vs {expect}", r[1]);
        assert!(
            (r[2] - 0.5 * 4.0).abs() < 1e-5,
            "on top of the blocker: {}",
            r[2]
        );
        assert_eq!(r[3], 0.0, "no surface");
        let bad = Surface {
            material: &[0, 0, 1, 0],
            ..s
        };
        assert!(point_light_radiance(&scene, &light, &bad, 0.05).is_err());
    }

    #[test]
    fn exposure_is_deterministic_and_noise_matches_poisson() {
        let radiance = vec![0.1f32; 256 * 64];
        let e = Exposure {
            electrons_per_unit: 6000.0,
            read_noise_electrons: 0.0,
            gain: 0.1,
        };
        let a = expose(&radiance, 256, &e, 7).unwrap();
        let b = expose(&radiance, 256, &e, 7).unwrap();
        let c = expose(&radiance, 256, &e, 8).unwrap();
        assert_eq!(a, b);
        assert_ne!(a, c);
        let mean = a.iter().map(|&x| x as f64).sum::<f64>() / a.len() as f64;
        let var = a.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / a.len() as f64;
        assert!((mean - 60.0).abs() < 0.2, "{mean}");
        // 600 electrons: variance 600 e^2 = 6 DN^2 (plus 1/12 from rounding).
        assert!((var - 6.08).abs() < 0.5, "{var}");
        assert!(expose(&radiance, 300, &e, 1).is_err());
        // Few electrons (exact Poisson draws): 30 electrons at 1 DN each, variance 30.
        let dim = vec![0.005f32; 256 * 64];
        let unit_gain = Exposure { gain: 1.0, ..e };
        let a = expose(&dim, 256, &unit_gain, 3).unwrap();
        let mean = a.iter().map(|&x| x as f64).sum::<f64>() / a.len() as f64;
        let var = a.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / a.len() as f64;
        assert!(
            (mean - 30.0).abs() < 0.2 && (var - 30.0).abs() < 2.0,
            "{mean} {var}"
        );
    }
}
