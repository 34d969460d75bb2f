//! `mvs`: the LAMVSNet multi-view stereo system.
