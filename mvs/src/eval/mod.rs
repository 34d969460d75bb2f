//! Scores (SPEC §11): depth maps against GT ([`depth`]), a point cloud
//! against a GT cloud ([`cloud`], DTU accuracy / completeness and a
//! Tanks-and-Temples-style F-score, nearest neighbours through [`grid`]),
//! a cloud against object silhouettes ([`silhouette`]), depth maps at COLMAP
//! feature tracks re-triangulated with the GT cameras ([`tracks`]), and the
//! similarity between two frames of a scene ([`align`]).

pub mod align;
pub mod cloud;
pub mod depth;
pub mod depth_scene;
pub mod grid;
pub mod silhouette;
pub mod tracks;
