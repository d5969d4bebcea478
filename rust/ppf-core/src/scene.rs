//! A scene prepared for matching: points with unit directions and their kd-tree.

use crate::error::Result;
use crate::features::FeatureKind;
use crate::geometry::Vec3;
use crate::model::check_oriented_points;
use crate::spatial::PointTree;

/// Scene points (same unit and direction kind as the model) indexed for queries.
pub struct SceneCloud {
    pub points: Vec<Vec3>,
    pub directions: Vec<Vec3>,
    pub tree: PointTree,
}

impl SceneCloud {
    /// Validates and indexes; directions are normalised (tangent lines get their canonical
    /// sign), zero-length ones are refused.
    pub fn new(
        points: Vec<Vec3>,
        directions: &[Vec3],
        kind: FeatureKind,
        pname: &'static str,
        dname: &'static str,
    ) -> Result<Self> {
        let directions = check_oriented_points(&points, directions, pname, dname, kind)?;
        let tree = PointTree::new(&points, pname)?;
        Ok(SceneCloud {
            points,
            directions,
            tree,
        })
    }

    /// The subset at `indices`.
    pub fn subset(&self, indices: &[usize], pname: &'static str) -> Result<Self> {
        let points: Vec<Vec3> = indices.iter().map(|&i| self.points[i]).collect();
        let directions: Vec<Vec3> = indices.iter().map(|&i| self.directions[i]).collect();
        let tree = PointTree::new(&points, pname)?;
        Ok(SceneCloud {
            points,
            directions,
            tree,
        })
    }

    pub fn len(&self) -> usize {
        self.points.len()
    }

    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }
}
