//! Ray casting against triangle meshes: the one home of parry in the core (its BVH does the
//! work). Renderers, sensors, shadows and piling are built on these two queries.

use crate::error::{invalid, Result};
use crate::geometry::{dot, is_finite, norm, normalize, sub, Vec3};
use crate::raster::{CandidateMap, PreparedTriangle};
use nalgebra::{Point3, Vector3};
use parry3d::query::{Ray, RayCast};
use parry3d::shape::{FeatureId, TriMesh};
use rayon::prelude::*;

/// A static set of triangles, each tagged with the instance it belongs to.
pub struct RayScene {
    mesh: TriMesh,
    vertices: Vec<Vec3>,
    triangles: Vec<[u32; 3]>,
    prepared: Vec<PreparedTriangle>,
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

/// What the z-buffer's candidates say about a ray.
enum CandidateHit {
    /// The first hit: distance and triangle.
    At(f32, u32),
    /// Only the BVH can tell (sub-cell geometry, or a hit that a sliver in front may hide).
    Unsure,
    /// No triangle near the ray at all.
    Nothing,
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
    if let Some(i) = origins.par_iter().position_first(|p| !is_finite(*p)) {
        return Err(invalid("origins", format!("origin {i} is not finite")));
    }
    unit_directions(directions)
}

/// The directions scaled to unit length (in parallel), or an error naming the first bad one.
fn unit_directions(directions: &[Vec3]) -> Result<Vec<Vec3>> {
    let dirs: Vec<Option<Vec3>> = directions.par_iter().map(|&d| normalize(d)).collect();
    if let Some(i) = dirs.iter().position(|d| d.is_none()) {
        return Err(invalid(
            "directions",
            format!("direction {i} has zero length or is not finite"),
        ));
    }
    Ok(dirs.into_iter().flatten().collect())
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
            vertices: vertices.to_vec(),
            triangles: triangles.to_vec(),
            prepared: triangles
                .iter()
                .map(|t| PreparedTriangle::new(t.map(|v| vertices[v as usize])))
                .collect(),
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

    /// First hits of rays that all start at `origin` (a camera's pixel rays), up to
    /// `max_distance`. Same answers as [`RayScene::cast`], found through a z-buffer of the
    /// scene around `origin` instead of one BVH traversal per ray (see [`crate::raster`]).
    pub fn cast_from_point(
        &self,
        origin: Vec3,
        directions: &[Vec3],
        max_distance: f32,
    ) -> Result<Vec<Hit>> {
        if !is_finite(origin) {
            return Err(invalid("origin", "must be finite"));
        }
        let dirs = unit_directions(directions)?;
        Ok(self.first_hits_from(origin, &dirs, max_distance))
    }

    /// Whether anything lies between `eye` and each of `targets`, ignoring the last
    /// `tolerance` before the target (its own surface): shadow tests towards a point light or a
    /// sensor's second camera, through a z-buffer around `eye`.
    pub fn occluded_from_point(
        &self,
        eye: Vec3,
        targets: &[Vec3],
        tolerance: f32,
    ) -> Result<Vec<bool>> {
        if !is_finite(eye) {
            return Err(invalid("eye", "must be finite"));
        }
        if let Some(i) = targets.iter().position(|p| !is_finite(*p)) {
            return Err(invalid("targets", format!("target {i} is not finite")));
        }
        if tolerance.is_nan() || tolerance < 0.0 {
            return Err(invalid(
                "tolerance",
                format!("must be >= 0, got {tolerance}"),
            ));
        }
        let (dirs, lengths): (Vec<Vec3>, Vec<f32>) = targets
            .par_iter()
            .map(|&t| {
                let d = sub(t, eye);
                let l = norm(d);
                let dir = if l > 0.0 {
                    d.map(|c| c / l)
                } else {
                    [0.0, 0.0, 1.0]
                };
                (dir, l - tolerance)
            })
            .unzip();
        let Some(map) = CandidateMap::build(&self.vertices, &self.triangles, eye, &dirs) else {
            return Ok(dirs
                .par_iter()
                .zip(&lengths)
                .map(|(&d, &l)| l > 0.0 && self.cast_one(eye, d, l).instance >= 0)
                .collect());
        };
        Ok(dirs
            .par_iter()
            .zip(&lengths)
            .map(|(&d, &l)| {
                // Occluded = the first hit comes before the target's own surface.
                l > 0.0
                    && match self.nearest_candidate_hit(&map, eye, d) {
                        CandidateHit::At(dist, _) => dist < l,
                        CandidateHit::Unsure => self.cast_one(eye, d, l).instance >= 0,
                        CandidateHit::Nothing => false,
                    }
            })
            .collect())
    }

    fn first_hits_from(&self, origin: Vec3, dirs: &[Vec3], max_distance: f32) -> Vec<Hit> {
        let Some(map) = CandidateMap::build(&self.vertices, &self.triangles, origin, dirs) else {
            return dirs
                .par_iter()
                .map(|&d| self.cast_one(origin, d, max_distance))
                .collect();
        };
        dirs.par_iter()
            .map(|&d| match self.nearest_candidate_hit(&map, origin, d) {
                CandidateHit::At(dist, t) if dist <= max_distance => self.hit_on(t, dist, d),
                CandidateHit::At(..) | CandidateHit::Nothing => MISS,
                CandidateHit::Unsure => self.cast_one(origin, d, max_distance),
            })
            .collect()
    }

    /// The first hit of ray `(origin, d)` among the triangles the z-buffer stores around it,
    /// or that only the BVH can tell.
    fn nearest_candidate_hit(&self, map: &CandidateMap, origin: Vec3, d: Vec3) -> CandidateHit {
        let candidates = map.candidates(d);
        let mut best: Option<(f32, u32)> = None;
        for &t in candidates.ids() {
            if let Some(dist) = self.prepared[t as usize].hit(origin, d) {
                if best.is_none_or(|(b, bt)| dist < b || (dist == b && t < bt)) {
                    best = Some((dist, t));
                }
            }
        }
        match best {
            // Behind an outline: a sliver in front may lie between the cell centres.
            Some((dist, _)) if candidates.hit_may_be_hidden(map, d, dist) => CandidateHit::Unsure,
            Some((dist, t)) => CandidateHit::At(dist, t),
            // Triangles nearby but none hit: geometry finer than a cell.
            None if !candidates.ids().is_empty() => CandidateHit::Unsure,
            None => CandidateHit::Nothing,
        }
    }

    fn hit_on(&self, triangle: u32, distance: f32, d: Vec3) -> Hit {
        let mut normal = self.prepared[triangle as usize].normal;
        if dot(normal, d) > 0.0 {
            normal = [-normal[0], -normal[1], -normal[2]];
        }
        Hit {
            distance,
            normal,
            triangle,
            instance: self.triangle_instance[triangle as usize] as i32,
        }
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

    /// Cubes at several places over a floor, the floor split into many small triangles.
    fn pile() -> RayScene {
        let mut v: Vec<Vec3> = Vec::new();
        let mut f: Vec<[u32; 3]> = Vec::new();
        let mut inst = Vec::new();
        for (k, (dx, dz)) in [(0.0, 0.0), (1.6, 0.7), (-1.4, 1.5), (0.3, 2.2)]
            .iter()
            .enumerate()
        {
            let (cv, cf) = cube(*dx);
            let base = v.len() as u32;
            v.extend(cv.iter().map(|p| [p[0], p[1] - 0.3 * k as f32, p[2] + dz]));
            f.extend(cf.iter().map(|t| [t[0] + base, t[1] + base, t[2] + base]));
            inst.extend(std::iter::repeat_n(k as u32, 12));
        }
        let n = 40;
        let base = v.len() as u32;
        for j in 0..=n {
            for i in 0..=n {
                v.push([
                    -4.0 + 8.0 * i as f32 / n as f32,
                    -4.0 + 8.0 * j as f32 / n as f32,
                    4.0,
                ]);
            }
        }
        for j in 0..n as u32 {
            for i in 0..n as u32 {
                let a = base + j * (n as u32 + 1) + i;
                f.push([a, a + 1, a + n as u32 + 1]);
                f.push([a + 1, a + n as u32 + 2, a + n as u32 + 1]);
                inst.extend([9, 9]);
            }
        }
        RayScene::new(&v, &f, inst).unwrap()
    }

    #[test]
    fn rays_from_one_point_agree_with_the_bvh() {
        let s = pile();
        // Off the grid of cube edges, so no ray runs exactly along one (either answer is right).
        let eye = [0.2137, 0.1093, -6.0];
        let mut dirs = Vec::new();
        for j in 0..120 {
            for i in 0..150 {
                let d = [(i as f32 - 75.0) / 160.0, (j as f32 - 60.0) / 160.0, 1.0];
                dirs.push(normalize(d).unwrap());
            }
        }
        let fast = s.cast_from_point(eye, &dirs, 100.0).unwrap();
        let slow = s.cast(&vec![eye; dirs.len()], &dirs, 100.0).unwrap();
        let mut differ = 0;
        let mut bvh_missed = 0;
        for (a, b) in fast.iter().zip(&slow) {
            if b.instance < 0 && a.instance >= 0 {
                // parry lets a few rays through shared vertices of the floor's triangles.
                bvh_missed += 1;
            } else if a.instance != b.instance
                || (a.distance - b.distance).abs() > 1e-4
                || (a.instance >= 0 && dot(a.normal, b.normal) < 0.999)
            {
                // The other side of an outline, or the other face at a crease.
                differ += 1;
            }
        }
        // Only rays grazing an edge may pick the other side of it.
        assert!(
            differ <= dirs.len() / 1000,
            "{differ} of {} rays differ",
            dirs.len()
        );
        assert!(bvh_missed <= dirs.len() / 100, "{bvh_missed}");
        assert!(fast.iter().filter(|h| h.instance == 9).count() > 1000);
        assert!(fast.iter().filter(|h| h.instance == 3).count() > 100);
    }

    #[test]
    fn shadows_from_one_point_agree_with_the_bvh() {
        let s = pile();
        let eye = [0.2, 0.1, -6.0];
        let mut dirs = Vec::new();
        for j in 0..90 {
            for i in 0..100 {
                dirs.push(
                    normalize([(i as f32 - 50.0) / 110.0, (j as f32 - 45.0) / 110.0, 1.0]).unwrap(),
                );
            }
        }
        let hits = s.cast_from_point(eye, &dirs, 100.0).unwrap();
        let points: Vec<Vec3> = hits
            .iter()
            .zip(&dirs)
            .filter(|(h, _)| h.instance >= 0)
            .map(|(h, d)| {
                [
                    eye[0] + d[0] * h.distance,
                    eye[1] + d[1] * h.distance,
                    eye[2] + d[2] * h.distance,
                ]
            })
            .collect();
        let light = [-3.0, -2.0, -4.0];
        let fast = s.occluded_from_point(light, &points, 1e-3).unwrap();
        let (starts, rays): (Vec<Vec3>, Vec<Vec3>) = points
            .iter()
            .map(|&p| (light, normalize(sub(p, light)).unwrap()))
            .unzip();
        let lengths: Vec<f32> = points.iter().map(|&p| norm(sub(p, light)) - 1e-3).collect();
        let slow = s.occluded(&starts, &rays, &lengths).unwrap();
        let differ = fast.iter().zip(&slow).filter(|(a, b)| a != b).count();
        let shadowed = slow.iter().filter(|&&o| o).count();
        assert!(
            shadowed > points.len() / 10 && shadowed < points.len() * 9 / 10,
            "{shadowed}"
        );
        assert!(
            differ <= points.len() / 200,
            "{differ} of {} differ",
            points.len()
        );
    }

    #[test]
    fn wide_ray_fans_fall_back_to_the_bvh() {
        let s = pile();
        let eye = [0.5, 0.5, 0.5]; // inside cube 0: rays in every direction
        let dirs: Vec<Vec3> = [
            [1.0, 0.0, 0.0],
            [-1.0, 0.0, 0.0],
            [0.0, 0.0, 1.0],
            [0.0, 1.0, 0.0],
        ]
        .to_vec();
        let fast = s.cast_from_point(eye, &dirs, 100.0).unwrap();
        let slow = s.cast(&[eye; 4], &dirs, 100.0).unwrap();
        assert_eq!(fast, slow);
    }

    #[test]
    fn bad_meshes_are_refused() {
        assert!(RayScene::new(&[[0.0; 3]; 3], &[], vec![]).is_err());
        assert!(RayScene::new(&[[0.0; 3]; 3], &[[0, 1, 5]], vec![0]).is_err());
        assert!(RayScene::new(&[[0.0; 3]; 3], &[[0, 1, 2]], vec![]).is_err());
    }
}
