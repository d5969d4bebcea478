//! Ray casting against triangle meshes: the one home of parry in the core (its BVH does the
//! work). Renderers, sensors, shadows and piling are built on these two queries.

use crate::error::{invalid, Result};
use crate::geometry::{is_finite, normalize, Vec3};
use nalgebra::{Point3, Vector3};
use parry3d::query::{Ray, RayCast};
use parry3d::shape::{FeatureId, TriMesh};
use rayon::prelude::*;

/// A static set of triangles, each tagged with the instance it belongs to.
pub struct RayScene {
    mesh: TriMesh,
    triangle_instance: Vec<u32>,
    n_triangles: usize,
}

/// The first surface a ray meets.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Hit {
    /// Distance along the (unit) ray; `f32::INFINITY` when nothing is hit.
    pub distance: f32,
    /// Unit geometric normal of the hit triangle, turned to face the ray's origin.
    pub normal: Vec3,
    /// Triangle index, or `u32::MAX` for no hit.
    pub triangle: u32,
    /// Instance of the triangle, or -1 for no hit.
    pub instance: i32,
}

const MISS: Hit = Hit {
    distance: f32::INFINITY,
    normal: [f32::NAN; 3],
    triangle: u32::MAX,
    instance: -1,
};

fn check_rays(origins: &[Vec3], directions: &[Vec3]) -> Result<Vec<Vec3>> {
    if origins.len() != directions.len() {
        return Err(invalid(
            "directions",
            format!(
                "needs one direction per origin: {} origins, {} directions",
                origins.len(),
                directions.len()
            ),
        ));
    }
    if let Some(i) = origins.iter().position(|p| !is_finite(*p)) {
        return Err(invalid("origins", format!("origin {i} is not finite")));
    }
    directions
        .iter()
        .enumerate()
        .map(|(i, &d)| {
            normalize(d).ok_or_else(|| {
                invalid(
                    "directions",
                    format!("direction {i} has zero length or is not finite"),
                )
            })
        })
        .collect()
}

impl RayScene {
    /// Builds the scene. `triangle_instance` tags each triangle (one id per triangle).
    pub fn new(
        vertices: &[Vec3],
        triangles: &[[u32; 3]],
        triangle_instance: Vec<u32>,
    ) -> Result<Self> {
        if triangles.is_empty() {
            return Err(invalid(
                "triangles",
                "needs at least one triangle, got none",
            ));
        }
        if triangle_instance.len() != triangles.len() {
            return Err(invalid(
                "instances",
                format!(
                    "needs one instance id per triangle: {} triangles, {} ids",
                    triangles.len(),
                    triangle_instance.len()
                ),
            ));
        }
        if let Some(i) = vertices.iter().position(|p| !is_finite(*p)) {
            return Err(invalid("vertices", format!("vertex {i} is not finite")));
        }
        if let Some(t) = triangles
            .iter()
            .position(|t| t.iter().any(|&v| v as usize >= vertices.len()))
        {
            return Err(invalid(
                "triangles",
                format!(
                    "triangle {t} refers to a vertex beyond the {} given",
                    vertices.len()
                ),
            ));
        }
        let pts: Vec<Point3<f32>> = vertices
            .iter()
            .map(|p| Point3::new(p[0], p[1], p[2]))
            .collect();
        let mesh = TriMesh::new(pts, triangles.to_vec())
            .map_err(|e| invalid("triangles", format!("not a usable triangle mesh: {e:?}")))?;
        Ok(RayScene {
            mesh,
            triangle_instance,
            n_triangles: triangles.len(),
        })
    }

    fn cast_one(&self, o: Vec3, d: Vec3, max_distance: f32) -> Hit {
        let ray = Ray::new(
            Point3::new(o[0], o[1], o[2]),
            Vector3::new(d[0], d[1], d[2]),
        );
        match self
            .mesh
            .cast_local_ray_and_get_normal(&ray, max_distance, false)
        {
            Some(h) => {
                let tri = match h.feature {
                    FeatureId::Face(f) => (f as usize % self.n_triangles) as u32,
                    _ => return MISS,
                };
                let n = h.normal;
                let mut normal = [n.x, n.y, n.z];
                if normal[0] * d[0] + normal[1] * d[1] + normal[2] * d[2] > 0.0 {
                    normal = [-normal[0], -normal[1], -normal[2]];
                }
                Hit {
                    distance: h.time_of_impact,
                    normal,
                    triangle: tri,
                    instance: self.triangle_instance[tri as usize] as i32,
                }
            }
            None => MISS,
        }
    }

    /// First hits of many rays (directions are normalised), in parallel; up to `max_distance`.
    pub fn cast(
        &self,
        origins: &[Vec3],
        directions: &[Vec3],
        max_distance: f32,
    ) -> Result<Vec<Hit>> {
        let dirs = check_rays(origins, directions)?;
        Ok(origins
            .par_iter()
            .zip(&dirs)
            .map(|(&o, &d)| self.cast_one(o, d, max_distance))
            .collect())
    }

    /// Whether anything lies on each segment from `origins[i]` along `directions[i]` up to
    /// `distances[i]` (shadow rays). Cheaper than [`RayScene::cast`].
    pub fn occluded(
        &self,
        origins: &[Vec3],
        directions: &[Vec3],
        distances: &[f32],
    ) -> Result<Vec<bool>> {
        let dirs = check_rays(origins, directions)?;
        if distances.len() != origins.len() {
            return Err(invalid("distances", "needs one distance per ray"));
        }
        Ok(origins
            .par_iter()
            .zip(&dirs)
            .zip(distances)
            .map(|((&o, &d), &m)| {
                let ray = Ray::new(
                    Point3::new(o[0], o[1], o[2]),
                    Vector3::new(d[0], d[1], d[2]),
                );
                m > 0.0 && self.mesh.cast_local_ray(&ray, m, false).is_some()
            })
            .collect())
    }

    /// Number of surface crossings of each ray (inside test: odd = inside a closed mesh).
    pub fn crossings(
        &self,
        origins: &[Vec3],
        directions: &[Vec3],
        instance: u32,
    ) -> Result<Vec<u32>> {
        let dirs = check_rays(origins, directions)?;
        Ok(origins
            .par_iter()
            .zip(&dirs)
            .map(|(&o, &d)| {
                let mut count = 0u32;
                let mut start = o;
                // March from hit to hit, nudging past each surface.
                for _ in 0..10_000 {
                    let h = self.cast_one(start, d, f32::MAX);
                    if h.instance < 0 {
                        break;
                    }
                    if h.instance as u32 == instance {
                        count += 1;
                    }
                    let step = h.distance + 1e-4 * (1.0 + h.distance);
                    start = [
                        start[0] + d[0] * step,
                        start[1] + d[1] * step,
                        start[2] + d[2] * step,
                    ];
                }
                count
            })
            .collect())
    }

    pub fn n_triangles(&self) -> usize {
        self.n_triangles
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Axis-aligned cube [0, 1]^3 as 12 triangles.
    fn cube(offset: f32) -> (Vec<Vec3>, Vec<[u32; 3]>) {
        let v: Vec<Vec3> = (0..8)
            .map(|i| {
                [
                    (i & 1) as f32 + offset,
                    ((i >> 1) & 1) as f32,
                    ((i >> 2) & 1) as f32,
                ]
            })
            .collect();
        let f = vec![
            [0, 2, 1],
            [1, 2, 3],
            [4, 5, 6],
            [5, 7, 6],
            [0, 1, 4],
            [1, 5, 4],
            [2, 6, 3],
            [3, 6, 7],
            [0, 4, 2],
            [2, 4, 6],
            [1, 3, 5],
            [3, 7, 5],
        ];
        (v, f)
    }

    #[test]
    fn hits_the_near_face_with_its_instance_and_distance() {
        let (mut v, mut f) = cube(0.0);
        let (v2, f2) = cube(3.0);
        let base = v.len() as u32;
        v.extend(v2);
        f.extend(f2.iter().map(|t| [t[0] + base, t[1] + base, t[2] + base]));
        let inst = (0..f.len()).map(|i| (i / 12) as u32).collect();
        let s = RayScene::new(&v, &f, inst).unwrap();
        let hits = s
            .cast(
                &[[0.5, 0.5, -2.0], [3.5, 0.5, 5.0], [10.0, 10.0, 10.0]],
                &[[0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [0.0, 0.0, 1.0]],
                100.0,
            )
            .unwrap();
        assert!((hits[0].distance - 2.0).abs() < 1e-5 && hits[0].instance == 0);
        assert!((hits[0].normal[2] + 1.0).abs() < 1e-5);
        assert!((hits[1].distance - 4.0).abs() < 1e-5 && hits[1].instance == 1);
        assert_eq!(hits[2].instance, -1);
        let occ = s
            .occluded(
                &[[0.5, 0.5, -2.0], [0.5, 0.5, -2.0]],
                &[[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]],
                &[1.5, 2.5],
            )
            .unwrap();
        assert_eq!(occ, vec![false, true]);
        let c = s
            .crossings(
                &[[0.5, 0.5, 0.5], [0.5, 0.5, -1.0]],
                &[[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]],
                0,
            )
            .unwrap();
        assert_eq!(c, vec![1, 2]);
    }

    #[test]
    fn bad_meshes_are_refused() {
        assert!(RayScene::new(&[[0.0; 3]; 3], &[], vec![]).is_err());
        assert!(RayScene::new(&[[0.0; 3]; 3], &[[0, 1, 5]], vec![0]).is_err());
        assert!(RayScene::new(&[[0.0; 3]; 3], &[[0, 1, 2]], vec![]).is_err());
    }
}
