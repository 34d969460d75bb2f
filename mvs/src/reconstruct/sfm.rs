//! The three COLMAP steps of `lamvs reconstruct` (features, matches,
//! mapper): each runs COLMAP into `*.partial` names, renames them into place
//! when it succeeds and returns its files and details for the step's marker
//! (`Run::step`).

use super::*;

/// Features: COLMAP SIFT on the CPU into `colmap/features.db`.
pub(super) fn features(run: &mut Run) -> Result<(Vec<(String, u64)>, Value)> {
    let n = run.scan.photos.len() as u64;
    run.progress.begin(Step::Features, n, "photos");
    // A truncated photograph fails here, by name, not silently in COLMAP.
    check_decodes(&run.scan)?;
    let dir = run.layout.dir.clone();
    let config = run.config;
    remove_outputs(
        &dir,
        &[
            "colmap/features.db",
            "colmap/features.db.partial",
            "colmap/features.db.partial-journal",
        ],
    )?;
    let list: String = run
        .scan
        .photos
        .iter()
        .map(|p| format!("{}\n", p.name))
        .collect();
    crate::io::write_atomic(&dir.join("colmap/image_list.txt"), list.as_bytes())?;
    let sfm = &config.sfm;
    let c = run.colmap()?.clone();
    let sub = "feature_extractor";
    let mut args = vec![
        os("--database_path"),
        dir.join("colmap/features.db.partial").into_os_string(),
        os("--image_path"),
        run.photos_abs.clone().into_os_string(),
        os(c.required_option(sub, &["--image_list_path"])?),
        dir.join("colmap/image_list.txt").into_os_string(),
        os(c.required_option(sub, &["--ImageReader.camera_model"])?),
        os(sfm.camera_model.name()),
        os(c.required_option(sub, &["--ImageReader.single_camera"])?),
        os(if sfm.single_camera { "1" } else { "0" }),
        os(c.required_option(
            sub,
            &["--SiftExtraction.use_gpu", "--FeatureExtraction.use_gpu"],
        )?),
        os("0"),
    ];
    let optional = [
        (
            &[
                "--SiftExtraction.max_image_size",
                "--FeatureExtraction.max_image_size",
            ][..],
            sfm.max_image_size.to_string(),
        ),
        (
            &["--SiftExtraction.max_num_features"][..],
            sfm.max_features.to_string(),
        ),
        (&["--log_to_stderr"][..], "1".to_string()),
    ];
    for (names, value) in optional {
        if let Some(flag) = c.option(sub, names) {
            args.push(os(flag));
            args.push(os(value));
        }
    }
    run.run_colmap(sub, args, n)?;
    rename(
        &dir.join("colmap/features.db.partial"),
        &dir.join("colmap/features.db"),
    )?;
    let files = list_files(&dir, &["colmap/features.db", "colmap/image_list.txt"])?;
    Ok((files, json!({"images": n, "colmap_version": c.version})))
}

/// Matches: every pair, on the CPU, into `colmap/database.db` (a copy of
/// the features database, so a redone matching starts from clean features).
pub(super) fn matches(run: &mut Run) -> Result<(Vec<(String, u64)>, Value)> {
    run.progress.begin(Step::Matches, 0, "blocks");
    let dir = run.layout.dir.clone();
    remove_outputs(
        &dir,
        &[
            "colmap/database.db",
            "colmap/database.db.partial",
            "colmap/database.db.partial-journal",
        ],
    )?;
    let partial = dir.join("colmap/database.db.partial");
    std::fs::copy(dir.join("colmap/features.db"), &partial)
        .map_err(|e| MvsError::io(&partial, "copying the features database", e))?;
    let c = run.colmap()?.clone();
    let sub = "exhaustive_matcher";
    let mut args = vec![
        os("--database_path"),
        partial.clone().into_os_string(),
        os(c.required_option(
            sub,
            &["--SiftMatching.use_gpu", "--FeatureMatching.use_gpu"],
        )?),
        os("0"),
    ];
    if let Some(flag) = c.option(sub, &["--log_to_stderr"]) {
        args.push(os(flag));
        args.push(os("1"));
    }
    run.run_colmap(sub, args, 0)?;
    rename(&partial, &dir.join("colmap/database.db"))?;
    Ok((list_files(&dir, &["colmap/database.db"])?, json!({})))
}

/// Mapper: incremental SfM into `colmap/sparse/{k}`; the largest model is
/// used and converted to TXT in `colmap/model/` (for people to read).
pub(super) fn mapper(run: &mut Run) -> Result<(Vec<(String, u64)>, Value)> {
    let n = run.scan.photos.len() as u64;
    run.progress.begin(Step::Mapper, n, "photos registered");
    let dir = run.layout.dir.clone();
    remove_outputs(
        &dir,
        &[
            "colmap/sparse",
            "colmap/sparse.partial",
            "colmap/model",
            "colmap/model.partial",
        ],
    )?;
    let partial = dir.join("colmap/sparse.partial");
    std::fs::create_dir_all(&partial).map_err(|e| MvsError::io(&partial, "creating", e))?;
    let sfm = run.config.sfm.clone();
    let c = run.colmap()?.clone();
    let sub = "mapper";
    let mut args = vec![
        os("--database_path"),
        dir.join("colmap/database.db").into_os_string(),
        os("--image_path"),
        run.photos_abs.clone().into_os_string(),
        os("--output_path"),
        partial.clone().into_os_string(),
    ];
    let optional = [
        (
            "--Mapper.abs_pose_min_num_inliers",
            sfm.abs_pose_min_inliers,
        ),
        ("--Mapper.init_min_num_inliers", sfm.init_min_inliers),
        ("--Mapper.min_model_size", sfm.min_model_size),
        ("--log_to_stderr", 1),
    ];
    for (name, value) in optional {
        match c.option(sub, &[name]) {
            Some(flag) => {
                args.push(os(flag));
                args.push(os(value.to_string()));
            }
            None => run.progress.note(&format!(
                "{} has no {name}; its own default is used",
                c.version
            )),
        }
    }
    run.run_colmap(sub, args, n)?;

    // The models COLMAP wrote (folders 0, 1, …), the largest first.
    let mut models = Vec::new();
    let entries = std::fs::read_dir(&partial).map_err(|e| MvsError::io(&partial, "listing", e))?;
    for entry in entries {
        let entry = entry.map_err(|e| MvsError::io(&partial, "listing", e))?;
        let Some(k) = entry
            .file_name()
            .to_str()
            .and_then(|s| s.parse::<usize>().ok())
        else {
            continue;
        };
        let (model, _) = ColmapModel::read(&entry.path())?;
        models.push((k, model));
    }
    models.sort_by(|a, b| b.1.images.len().cmp(&a.1.images.len()).then(a.0.cmp(&b.0)));
    let Some((best, model)) = models.first() else {
        return Err(too_few(
            &run.scan.dir,
            format!(
                "COLMAP registered none of the {} photographs (no initial pair with enough \
                 matches; its output is in {})",
                n,
                run.log().display()
            ),
            run.config.scene_settings().n_views,
        ));
    };
    rename(&partial, &dir.join("colmap/sparse"))?;
    let model_dir = format!("colmap/sparse/{best}");
    let mut registered: Vec<String> = model.images.values().map(|im| im.name.clone()).collect();
    registered.sort();
    let not_registered: Vec<String> = run
        .scan
        .photos
        .iter()
        .filter(|p| registered.binary_search(&p.name).is_err())
        .map(|p| p.name.clone())
        .collect();
    let errors: Vec<f64> = model
        .points
        .values()
        .map(|p| p.error)
        .filter(|e| *e >= 0.0 && e.is_finite())
        .collect();
    let details = MapperDetails {
        model_dir: model_dir.clone(),
        model_sizes: models.iter().map(|(_, m)| m.images.len()).collect(),
        not_registered,
        mean_reprojection_error_px: errors.iter().sum::<f64>() / errors.len().max(1) as f64,
        points: model.points.len(),
        observations: model.points.values().map(|p| p.track.len()).sum(),
        cameras: model
            .cameras
            .values()
            .map(|c| (c.model.name().to_string(), c.params.clone()))
            .collect(),
        colmap_version: c.version.clone(),
        registered,
    };

    // TXT for people to read.
    let txt = dir.join("colmap/model.partial");
    std::fs::create_dir_all(&txt).map_err(|e| MvsError::io(&txt, "creating", e))?;
    let mut args = vec![
        os("--input_path"),
        dir.join(&model_dir).into_os_string(),
        os("--output_path"),
        txt.clone().into_os_string(),
        os("--output_type"),
        os("TXT"),
    ];
    if let Some(flag) = c.option("model_converter", &["--log_to_stderr"]) {
        args.push(os(flag));
        args.push(os("1"));
    }
    run.run_colmap("model_converter", args, 0)?;
    rename(&txt, &dir.join("colmap/model"))?;
    let files = list_files(&dir, &["colmap/sparse", "colmap/model"])?;
    Ok((files, to_value(&details)?))
}
