//! Seeded, deterministic fuzzing of every reader and of the numeric flags of
//! the subcommands (issue 13): mutated valid files (byte flips, truncations,
//! splices of large numbers) and random bytes must parse or give an error —
//! never panic — and no single case may allocate more than [`CASE_BUDGET`]
//! bytes on its thread (a counting global allocator measures it; a request
//! beyond [`HARD_LIMIT`] is refused, which aborts the test loudly).
//!
//! `LAMVS_FUZZ_CASES=N` sets the number of mutations per reader (default 150,
//! about a second in total); the long run in docs/reliability.md used 100,841
//! inputs in total under `prlimit --as=2147483648`.

mod common;
use common::XorShift;

use clap::Parser;
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::io::Write as _;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};

/// Peak bytes one case may hold at once on its thread (above its start).
const CASE_BUDGET: usize = 512 << 20;
/// Largest single request served at all.
const HARD_LIMIT: usize = 1 << 30;

struct Counting;

thread_local! {
    static LIVE: Cell<isize> = const { Cell::new(0) };
    static PEAK: Cell<isize> = const { Cell::new(0) };
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if layout.size() > HARD_LIMIT {
            let _ = std::io::stderr().write_all(b"fuzz: a single allocation above 1 GiB\n");
            return std::ptr::null_mut();
        }
        let _ = LIVE.try_with(|l| {
            let v = l.get() + layout.size() as isize;
            l.set(v);
            let _ = PEAK.try_with(|p| p.set(p.get().max(v)));
        });
        // SAFETY: forwarded unchanged to the system allocator.
        unsafe { System.alloc(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        let _ = LIVE.try_with(|l| l.set(l.get() - layout.size() as isize));
        // SAFETY: `ptr` came from `System.alloc` with this layout.
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static ALLOC: Counting = Counting;

/// Mutations per reader.
fn cases() -> usize {
    std::env::var("LAMVS_FUZZ_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(150)
}

/// Totals of one reader's run.
#[derive(Default, Debug)]
struct Tally {
    inputs: usize,
    accepted: usize,
    panics: usize,
    peak: usize,
}

/// Runs `parse` on `input` on this thread: no panic, peak within budget.
fn run_case(tally: &mut Tally, what: &str, input: &[u8], parse: &dyn Fn(&[u8]) -> bool) {
    let start = LIVE.with(Cell::get);
    PEAK.with(|p| p.set(start));
    let result = catch_unwind(AssertUnwindSafe(|| parse(input)));
    let peak = (PEAK.with(Cell::get) - start).max(0) as usize;
    tally.inputs += 1;
    tally.peak = tally.peak.max(peak);
    match result {
        Ok(ok) => tally.accepted += usize::from(ok),
        Err(_) => {
            tally.panics += 1;
            eprintln!(
                "{what}: panic on a {}-byte input starting {:?}",
                input.len(),
                String::from_utf8_lossy(&input[..input.len().min(80)])
            );
        }
    }
    assert!(
        peak <= CASE_BUDGET,
        "{what}: one input held {peak} bytes (budget {CASE_BUDGET})"
    );
}

/// Strings that hit bounds: huge counts, wrapping values, non-finite floats.
const SPLICES: &[&str] = &[
    "18446744073709551615",
    "9223372036854775808",
    "4294967297",
    "1000000000000",
    "-1",
    "0",
    "nan",
    "inf",
    "1e308",
    "1e-300",
    "65536",
    "\n",
    " ",
];

/// One seeded mutation of `seed`: flip, truncate, duplicate, or splice a number.
fn mutate(rng: &mut XorShift, seed: &[u8]) -> Vec<u8> {
    let mut b = seed.to_vec();
    let n = 1 + rng.below(4);
    for _ in 0..n {
        let len = b.len().max(1);
        match rng.below(6) {
            0 if !b.is_empty() => {
                let i = rng.below(b.len());
                b[i] = rng.next() as u8;
            }
            1 => b.truncate(rng.below(len)),
            2 if !b.is_empty() => {
                let i = rng.below(b.len());
                let j = (i + 1 + rng.below(16)).min(b.len());
                let piece = b[i..j].to_vec();
                b.splice(i..i, piece);
            }
            3 | 4 => {
                // Replace a run of digits (or any spot) by a bound-hitting number.
                let i = rng.below(len).min(b.len());
                let mut j = i;
                while j < b.len() && (b[j].is_ascii_digit() || b[j] == b'.') {
                    j += 1;
                }
                let s = SPLICES[rng.below(SPLICES.len())].as_bytes();
                b.splice(i..j, s.iter().copied());
            }
            _ => {
                // Binary formats: overwrite 8 bytes with a huge little-endian count.
                if b.len() >= 8 {
                    let i = rng.below(b.len() - 7);
                    let v = [u64::MAX, 1 << 63, 1 << 32 | 1, 1 << 40][rng.below(4)];
                    b[i..i + 8].copy_from_slice(&v.to_le_bytes());
                }
            }
        }
    }
    b
}

/// Fuzzes one reader: the seeds, every mutation, random bytes.
fn fuzz(what: &str, seeds: &[Vec<u8>], seed: u64, parse: &dyn Fn(&[u8]) -> bool) -> Tally {
    let mut rng = XorShift(seed | 1);
    let mut tally = Tally::default();
    for s in seeds {
        run_case(&mut tally, what, s, parse);
    }
    let n = cases();
    for k in 0..n {
        let input = if k % 10 == 9 {
            let len = rng.below(400);
            rng.bytes(len)
        } else {
            mutate(&mut rng, &seeds[k % seeds.len()])
        };
        run_case(&mut tally, what, &input, parse);
    }
    println!("{what}: {tally:?}");
    assert_eq!(tally.panics, 0, "{what}: {} panics", tally.panics);
    tally
}

fn fixture(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../tests/fixtures")
        .join(rel)
}

fn read(rel: &str) -> Vec<u8> {
    std::fs::read(fixture(rel)).unwrap()
}

/// A reader of a file: writes the input to `dir/name` first.
fn via_file<'a>(
    dir: &'a Path,
    name: &'a str,
    reader: impl Fn(&Path) -> bool + 'a,
) -> impl Fn(&[u8]) -> bool + 'a {
    move |bytes: &[u8]| {
        let path = dir.join(name);
        std::fs::write(&path, bytes).unwrap();
        reader(&path)
    }
}

const TEMPLE: &str = "middlebury_temple";

#[test]
fn fuzz_text_formats() {
    use mvs::io::{cam, pair};
    let p = Path::new("fuzz");
    let cams = vec![
        read(&format!("{TEMPLE}/cams/00000000_cam.txt")),
        read(&format!("{TEMPLE}/cams/00000005_cam.txt")),
    ];
    fuzz("cam", &cams, 11, &|b| {
        let Ok(c) = cam::parse_cam(p, &String::from_utf8_lossy(b)) else {
            return false;
        };
        // The derived hypothesis list too: finite, increasing or an error.
        c.depth.is_some_and(|d| {
            d.hypotheses(cam::DepthStepRule::Rescaled, 192, 1.06)
                .is_ok()
                && d.hypotheses(cam::DepthStepRule::FirstTwo, 192, 1.06)
                    .is_ok()
        })
    });
    fuzz("pair", &[read(&format!("{TEMPLE}/pair.txt"))], 12, &|b| {
        pair::parse_pair(p, &String::from_utf8_lossy(b)).is_ok()
    });
    let manifest = read("golden/s0_64x96_v5/manifest.json");
    fuzz("golden manifest", &[manifest], 13, &|b| {
        mvs::golden::Manifest::parse(p, &String::from_utf8_lossy(b)).is_ok()
    });
    let dir = common::TempDir::new("fuzz-text");
    let d = dir.path();
    fuzz(
        "list",
        &[b"scan1\nscan4\n# c\n".to_vec()],
        14,
        &via_file(d, "list.txt", |p| mvs::data::lists::read_list(p).is_ok()),
    );
    fuzz(
        "middlebury par",
        &[read("middlebury_par/templeSR_par.txt")],
        15,
        &via_file(d, "par.txt", |p| {
            mvs::import::middlebury::read_par(p).is_ok()
        }),
    );
    let settings = br#"{"scan1": {"views": 5, "max_size": "512x640", "conf": [0.1, 0.2, 0.3]}}"#;
    fuzz(
        "infer scene settings",
        &[settings.to_vec()],
        16,
        &via_file(d, "s.json", |p| {
            mvs::infer::settings::read_scene_settings(p).is_ok()
        }),
    );
}

#[test]
fn fuzz_binary_formats() {
    use mvs::io::{pfm, ply};
    let p = Path::new("fuzz");
    let depth = tensor::Tensor::from_fn(&[4, 5], |i| i as f32);
    let pfms = vec![
        pfm::encode_pfm(&depth, pfm::Endian::Little).unwrap(),
        pfm::encode_pfm(&depth, pfm::Endian::Big).unwrap(),
    ];
    fuzz("pfm", &pfms, 21, &|b| pfm::parse_pfm(p, b).is_ok());
    let cloud = ply::PointCloud {
        points: vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]],
        colors: vec![[1, 2, 3], [4, 5, 6]],
    };
    let plys = vec![
        ply::encode_ply(&cloud, ply::PlyFormat::BinaryLittleEndian).unwrap(),
        ply::encode_ply(&cloud, ply::PlyFormat::Ascii).unwrap(),
    ];
    fuzz("ply", &plys, 22, &|b| ply::parse_ply(p, b).is_ok());
    let dir = common::TempDir::new("fuzz-bin");
    let img = tensor::Tensor::from_fn(&[3, 6, 5], |i| (i % 7) as f32 / 7.0);
    let mut images = Vec::new();
    for name in ["a.png", "a.jpg"] {
        let path = dir.path().join(name);
        mvs::io::image::write_rgb(&path, &img).unwrap();
        images.push(std::fs::read(&path).unwrap());
    }
    fuzz("image", &images, 23, &|b| {
        mvs::io::image::parse_rgb(p, b).is_ok()
    });
    let st = vec![
        read("layers/kernel_interpolate_bilinear_actrue_3x4.safetensors"),
        read("torch_ckpt/small_ddp.safetensors"),
    ];
    fuzz("safetensors", &st, 24, &|b| {
        layers::safetensors::parse(b).is_ok()
    });
    fuzz(
        "npy",
        &[read("golden/s0_64x96_v5/eval_loss.npy")],
        25,
        &|b| layers::npy::parse(b).is_ok(),
    );
    let mut params = layers::Params::<f32>::new();
    let mut init = layers::Init::new(1);
    init.add_conv(&mut params, "c", &[2, 1, 3, 3], false, true)
        .unwrap();
    let adam = layers::Adam::new(layers::AdamConfig::default()).unwrap();
    let ckpt = layers::Checkpoint {
        model_config: "cfg".into(),
        epoch: 1,
        step: 3,
        params,
        optimizer: Some(adam),
        trainer_state: Some("{}".into()),
    }
    .to_bytes()
    .unwrap();
    fuzz("checkpoint", &[ckpt], 26, &|b| {
        layers::Checkpoint::<f32>::from_bytes(b).is_ok()
    });
}

#[test]
fn fuzz_imports() {
    let p = Path::new("fuzz.ckpt");
    let torch = vec![
        read("torch_ckpt/small_ddp.ckpt"),
        read("torch_ckpt/legacy.ckpt"),
        read("torch_ckpt/malicious.ckpt"),
    ];
    fuzz("torch zip", &torch, 31, &|b| {
        mvs::import::zip::ZipArchive::from_bytes(p, b.to_vec()).is_ok()
    });
    let pickle = {
        let z = mvs::import::zip::ZipArchive::from_bytes(p, torch[0].clone()).unwrap();
        let e = z
            .entries()
            .iter()
            .find(|e| e.name.ends_with("data.pkl"))
            .unwrap()
            .clone();
        z.data(&e).unwrap().to_vec()
    };
    fuzz("pickle", &[pickle], 32, &|b| {
        mvs::import::pickle::unpickle(p, "data.pkl", b).is_ok()
    });
    let dir = common::TempDir::new("fuzz-import");
    let d = dir.path();
    fuzz(
        "torch checkpoint",
        &torch,
        33,
        &via_file(d, "m.ckpt", |p| {
            mvs::import::torch::read_checkpoint(p).is_ok()
        }),
    );
    // COLMAP: one file of the model mutated at a time, the others valid.
    for (format, names) in [
        ("txt", ["cameras.txt", "images.txt", "points3D.txt"]),
        ("bin", ["cameras.bin", "images.bin", "points3D.bin"]),
    ] {
        let model = d.join(format);
        std::fs::create_dir_all(&model).unwrap();
        for n in names {
            std::fs::copy(
                fixture(&format!("colmap_temple/sparse_{format}/{n}")),
                model.join(n),
            )
            .unwrap();
        }
        for (k, n) in names.iter().enumerate() {
            let original = read(&format!("colmap_temple/sparse_{format}/{n}"));
            // Large files: mutate a prefix-sized sample to keep CI fast.
            fuzz(
                &format!("colmap {n}"),
                std::slice::from_ref(&original),
                40 + k as u64,
                &|b| {
                    std::fs::write(model.join(n), b).unwrap();
                    mvs::import::colmap::ColmapModel::read(&model).is_ok()
                },
            );
            std::fs::write(model.join(n), &original).unwrap();
        }
    }
}

/// The dataset loaders on a copy of the temple (test layout) and a tiny
/// synthetic DTU / BlendedMVS set, with one file replaced by a mutation.
#[test]
fn fuzz_dataset_loaders() {
    let dir = common::TempDir::new("fuzz-data");
    let d = dir.path();
    let mut config = mvs::synth::SynthConfig::new(2, 4, 32, 40);
    config.score_points = 30;
    config.supersample = 1;
    mvs::synth::generate(&config, d, &|| {}).unwrap();
    let test_scene = d.join("test/scan1");
    let load_test = |_: &Path| {
        let mut c = mvs::data::TestConfig::new(&test_scene);
        c.n_views = 3;
        mvs::data::TestDataset::open(c)
            .and_then(|ds| {
                use mvs::data::MvsDataset as _;
                ds.get(0, 0)
            })
            .is_ok()
    };
    let load_dtu = |_: &Path| {
        let mut c = mvs::data::DtuTrainConfig::new(d.join("dtu"), vec!["scan1".into()]);
        c.n_views = 3;
        mvs::data::DtuTrainDataset::open(c)
            .and_then(|ds| {
                use mvs::data::MvsDataset as _;
                ds.get(0, 0)
            })
            .is_ok()
    };
    let load_blended = |_: &Path| {
        let mut c = mvs::data::BlendedConfig::new(d.join("blended"), vec!["scan1".into()]);
        c.n_views = 3;
        c.augment = false;
        mvs::data::BlendedDataset::open(c)
            .and_then(|ds| {
                use mvs::data::MvsDataset as _;
                ds.get(0, 0)
            })
            .is_ok()
    };
    type Loader<'a> = &'a dyn Fn(&Path) -> bool;
    let targets: [(&str, PathBuf, Loader); 6] = [
        ("test pair.txt", test_scene.join("pair.txt"), &load_test),
        (
            "test cam",
            test_scene.join("cams/00000000_cam.txt"),
            &load_test,
        ),
        ("dtu pair.txt", d.join("dtu/Cameras/pair.txt"), &load_dtu),
        (
            "dtu depth pfm",
            d.join("dtu/Depths_raw/scan1/depth_map_0000.pfm"),
            &load_dtu,
        ),
        (
            "blended cam",
            d.join("blended/scan1/cams/00000000_cam.txt"),
            &load_blended,
        ),
        (
            "blended image",
            d.join("blended/scan1/blended_images/00000000.jpg"),
            &load_blended,
        ),
    ];
    for (k, (what, path, load)) in targets.iter().enumerate() {
        let original = std::fs::read(path).unwrap();
        assert!(load(path), "{what}: the unmutated set must load");
        fuzz(what, std::slice::from_ref(&original), 50 + k as u64, &|b| {
            std::fs::write(path, b).unwrap();
            load(path)
        });
        std::fs::write(path, &original).unwrap();
    }
}

/// Every subcommand's numeric flags: parsed by clap, then the validation the
/// command runs first (no long work is started).
#[derive(Parser)]
#[allow(clippy::large_enum_variant)]
enum Cli {
    Bench(mvs::cli::bench::BenchArgs),
    Demo(mvs::cli::demo::DemoArgs),
    Forward(mvs::cli::forward::ForwardArgs),
    Infer(mvs::cli::infer::InferArgs),
    Train(mvs::cli::train::TrainArgs),
    Fuse(mvs::cli::fuse::FuseArgs),
}

#[test]
fn fuzz_numeric_flags() {
    let flags: &[(&str, &[&str])] = &[
        (
            "bench",
            &[
                "infer",
                "--size",
                "--views",
                "--warmup",
                "--repeats",
                "--calib-size",
                "--wait-idle",
            ],
        ),
        ("demo", &["--size", "--views", "--temple-size", "--seed"]),
        (
            "forward",
            &[
                "case",
                "--tie-gap",
                "--prob-tol",
                "--bn-tol",
                "--grad-rel-tol",
            ],
        ),
        (
            "infer",
            &[
                "scene",
                "--model",
                "m",
                "--out",
                "o",
                "--views",
                "--max-size",
                "--num-depth",
                "--interval-scale",
                "--batch",
                "--train-views",
            ],
        ),
        (
            "train",
            &[
                "--layout",
                "synth",
                "--out",
                "o",
                "--batch-size",
                "--crop",
                "--threads",
                "--max-steps",
                "--views",
            ],
        ),
        ("fuse", &["scene", "--out", "o.ply"]),
    ];
    let values = [
        "0",
        "1",
        "5",
        "32",
        "64x96",
        "40x40",
        "0x0",
        "8192x8192",
        "99999x99999",
        "18446744073709551615",
        "-1",
        "nan",
        "inf",
        "1e308",
        "1e-300",
        "2.5",
    ];
    let mut rng = XorShift(0xF1A6);
    let n = cases();
    let mut tally = Tally::default();
    std::env::set_var("LAMVS_MEMORY_LIMIT_MIB", "16384");
    for k in 0..n.max(60) {
        let (cmd, opts) = flags[k % flags.len()];
        let mut argv = vec!["lamvs".to_string(), cmd.to_string()];
        let mut i = 0;
        while i < opts.len() {
            let o = opts[i];
            if !o.starts_with("--") || opts.get(i + 1).is_some_and(|v| !v.starts_with("--")) {
                // A fixed positional or `--flag value` pair.
                argv.push(o.into());
                if o.starts_with("--") {
                    argv.push(opts[i + 1].into());
                    i += 1;
                }
            } else if rng.below(2) == 0 {
                argv.push(o.into());
                argv.push(values[rng.below(values.len())].into());
            }
            i += 1;
        }
        let parse = |_: &[u8]| match Cli::try_parse_from(&argv) {
            Err(_) => false,
            Ok(Cli::Bench(a)) => a.validate().is_ok(),
            Ok(Cli::Demo(a)) => a.validate().is_ok(),
            Ok(Cli::Forward(a)) => a.validate().is_ok(),
            Ok(Cli::Infer(a)) => mvs::cli::infer::settings_from_args(&a).is_ok(),
            Ok(Cli::Train(a)) => mvs::cli::train::config_from_args(&a).is_ok(),
            Ok(Cli::Fuse(a)) => a.config().is_ok(),
        };
        run_case(&mut tally, &format!("{argv:?}"), &[], &parse);
    }
    println!("flags: {tally:?}");
    assert_eq!(tally.panics, 0);
}
