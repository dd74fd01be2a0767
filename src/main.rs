//! `hdvpd`: run the HD-VPD runtime from the command line.

mod alloc_counter;
mod bench;
mod cli_vision;
mod control_bench;
mod dynamics_cmd;
mod edit_cmd;
mod episode_frames;
mod episode_rollout;
mod inspect_cmd;
mod plan_bench;
mod plan_cmd;
mod plot;
mod state;

use std::path::PathBuf;

use clap::{Parser, Subcommand};
use hdvpd_runtime::kernels::{KernelChoice, KernelSet, MatmulPrecision};

#[global_allocator]
static ALLOCATOR: alloc_counter::CountingAllocator = alloc_counter::CountingAllocator;

#[derive(Parser)]
#[command(name = "hdvpd", version, about = "HD-VPD world model runtime")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// One dynamics step from a safetensors state file (see README "dynamics I/O").
    Dynamics {
        #[arg(long)]
        weights: PathBuf,
        #[arg(long)]
        input: PathBuf,
        #[arg(long)]
        output: PathBuf,
        /// Seed for anchor sampling when the input holds no anchors.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long, default_value_t = 2)]
        threads: usize,
        /// Weight matmul arithmetic: f32 (reference) or bf16 (AMX tiles; Sapphire
        /// Rapids or later).
        #[arg(long, default_value = "f32")]
        precision: MatmulPrecision,
    },
    /// Latency of a stage on synthetic scenes: the dynamics step (variant from the
    /// weights), the encoder (2 cameras, 240×320 and 480×640, 65536 particles), the
    /// renderer (131072 particles, 120×160 and 480×640), the control step
    /// (`control`: encode 2 × 240×320 + one dynamics step at 65536, timed together),
    /// or a planner candidate (`plan`: a 9-step rollout + push cost; default
    /// 16384,65536 particles; --steps = timed candidates).
    Bench {
        #[arg(long)]
        weights: PathBuf,
        /// dynamics, encode, render, control or plan.
        #[arg(long, default_value = "dynamics")]
        stage: String,
        /// Particle counts, comma-separated (default 4096,16384,32768,65536,131072;
        /// 16384,65536 for `plan`; 65536 for `control`).
        #[arg(long, value_delimiter = ',')]
        particles: Option<Vec<usize>>,
        #[arg(long, default_value_t = 2)]
        threads: usize,
        /// Timed steps per particle count (after 2 warm-up steps).
        #[arg(long, default_value_t = 20)]
        steps: usize,
        /// One JSON object per line instead of a table.
        #[arg(long)]
        json: bool,
        /// Weight matmul arithmetic: f32 (reference) or bf16 (AMX tiles; Sapphire
        /// Rapids or later).
        #[arg(long, default_value = "f32")]
        precision: MatmulPrecision,
        /// Fastest kernel set the kernels may use: avx512, avx2 or
        /// portable (default: the fastest this CPU has). Lets an AVX-512 machine
        /// measure what an AVX2 + FMA CPU runs.
        #[arg(long)]
        kernel_set: Option<String>,
        /// `--stage render`: stop a ray once its transmittance falls below this
        /// (docs/model.md, "Early ray termination"; the renderer's default 1e-3;
        /// 0 = off, the exact composite).
        #[arg(long, default_value_t = hdvpd_runtime::render::DEFAULT_TRANSMITTANCE_CUTOFF)]
        transmittance_cutoff: f32,
    },
    /// Evaluate a planning set's candidate plans (docs/data.md "Planning sets"):
    /// encode the shared step-0 scene once, roll every candidate, score it with the
    /// paper's push or grasp cost, rank; compare with the set's true outcomes
    /// (Spearman ρ, chosen plan's true error, grasp success). Writes plan.json,
    /// plan.png (cost vs plan parameter: red predicted, blue true), best/worst.png
    /// and .ply (final states) into --output.
    Plan {
        #[arg(long)]
        weights: PathBuf,
        /// A planning set's folder (DATASET/planning/NAME), or a dataset with one set.
        #[arg(long)]
        set: PathBuf,
        #[arg(long)]
        output: PathBuf,
        /// Push: goal box displacement along +y in metres (default 0.075); grasp: lift
        /// height in metres (default 0.2).
        #[arg(long, allow_hyphen_values = true)]
        goal: Option<f32>,
        /// Default: the model config's particle count.
        #[arg(long)]
        particles: Option<usize>,
        /// Stop starting candidates that would end past this many ms after encoding;
        /// report the best so far.
        #[arg(long)]
        deadline_ms: Option<f64>,
        /// Select the object as the particles inside this box, `xmin,ymin,zmin,xmax,ymax,zmax`
        /// (world, m) instead of by the episode's evaluation-only object ids.
        #[arg(
            long,
            value_delimiter = ',',
            allow_hyphen_values = true,
            conflicts_with = "select_sphere"
        )]
        select_box: Option<Vec<f32>>,
        /// Or inside this sphere, `x,y,z,radius`.
        #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
        select_sphere: Option<Vec<f32>>,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long, default_value_t = 2)]
        threads: usize,
        #[arg(long, default_value = "f32")]
        precision: MatmulPrecision,
    },
    /// Scene editing in 3D: encode step --step of an episode, select an object's
    /// particles (--object NAME by the episode's evaluation-only ids, or a box /
    /// sphere), apply one edit (--translate, --rotate-z, --delete or --duplicate),
    /// render original and edited from every camera, optionally roll both forward
    /// --horizon steps along the episode's skeletons. Writes edit.png (per camera:
    /// truth | original | edited | difference), edit.json and PLYs into --output.
    Edit {
        #[arg(long)]
        weights: PathBuf,
        #[arg(long)]
        episode: PathBuf,
        #[arg(long, default_value_t = 0)]
        step: usize,
        #[arg(long, conflicts_with_all = ["select_box", "select_sphere"])]
        object: Option<String>,
        /// `xmin,ymin,zmin,xmax,ymax,zmax` (world, m).
        #[arg(
            long,
            value_delimiter = ',',
            allow_hyphen_values = true,
            conflicts_with = "select_sphere"
        )]
        select_box: Option<Vec<f32>>,
        /// `x,y,z,radius` (world, m).
        #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
        select_sphere: Option<Vec<f32>>,
        /// Move the selection by `dx,dy,dz` (m).
        #[arg(long, value_delimiter = ',', allow_hyphen_values = true,
              conflicts_with_all = ["rotate_z", "delete", "duplicate"])]
        translate: Option<Vec<f32>>,
        /// Rotate the selection about the vertical through its centroid (degrees).
        #[arg(long, allow_hyphen_values = true, conflicts_with_all = ["delete", "duplicate"])]
        rotate_z: Option<f32>,
        /// Remove the selection.
        #[arg(long, conflicts_with = "duplicate")]
        delete: bool,
        /// Add a copy of the selection moved by `dx,dy,dz` (m).
        #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
        duplicate: Option<Vec<f32>>,
        /// Also roll original and edited forward this many steps.
        #[arg(long)]
        horizon: Option<usize>,
        #[arg(long)]
        particles: Option<usize>,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long, default_value_t = 2)]
        threads: usize,
        #[arg(long)]
        output: PathBuf,
    },
    /// Dataset inspection: the model's loss on every snippet of a dataset (inputs
    /// reconstructed + predicted steps, all cameras), a histogram with the
    /// threshold median + k·MAD, the outliers ranked with their worst frame (camera,
    /// step) and a thumbnail (truth | prediction). Writes inspect.json,
    /// histogram.png, outliers/*.png into --output.
    Inspect {
        #[arg(long)]
        weights: PathBuf,
        #[arg(long)]
        dataset: PathBuf,
        #[arg(long)]
        output: PathBuf,
        /// A split of the manifest, or `all`.
        #[arg(long, default_value = "all")]
        split: String,
        /// Predicted steps per snippet (after the 2 inputs).
        #[arg(long, default_value_t = 2)]
        predicted: usize,
        /// Steps between snippet starts.
        #[arg(long, default_value_t = 3)]
        stride: usize,
        /// Score only the first this many snippets (a sample).
        #[arg(long)]
        max_snippets: Option<usize>,
        /// Outlier threshold: median + k·MAD (MAD scaled to σ for normal data).
        #[arg(long, default_value_t = 3.0)]
        k: f64,
        /// Thumbnails of the top outliers.
        #[arg(long, default_value_t = 8)]
        thumbnails: usize,
        #[arg(long)]
        particles: Option<usize>,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long, default_value_t = 2)]
        threads: usize,
    },
    #[command(flatten)]
    Vision(cli_vision::VisionCommand),
}

fn vec3(what: &str, v: &[f32]) -> Result<[f32; 3], Box<dyn std::error::Error>> {
    match *v {
        [x, y, z] => Ok([x, y, z]),
        _ => Err(format!("{what}: need 3 numbers dx,dy,dz, got {}", v.len()).into()),
    }
}

fn edit_of(
    translate: Option<Vec<f32>>,
    rotate_z: Option<f32>,
    delete: bool,
    duplicate: Option<Vec<f32>>,
) -> Result<hdvpd_runtime::plan::Edit, Box<dyn std::error::Error>> {
    use hdvpd_runtime::plan::Edit;
    Ok(match (translate, rotate_z, delete, duplicate) {
        (Some(t), None, false, None) => Edit::Translate(vec3("--translate", &t)?),
        (None, Some(deg), false, None) => Edit::Rotate {
            axis: [0.0, 0.0, 1.0],
            radians: deg.to_radians(),
        },
        (None, None, true, None) => Edit::Delete,
        (None, None, false, Some(d)) => Edit::Duplicate(vec3("--duplicate", &d)?),
        _ => {
            return Err("give exactly one of --translate, --rotate-z, --delete, --duplicate".into())
        }
    })
}

fn region(
    select_box: Option<Vec<f32>>,
    select_sphere: Option<Vec<f32>>,
) -> Result<Option<hdvpd_runtime::plan::Region>, Box<dyn std::error::Error>> {
    use hdvpd_runtime::plan::Region;
    Ok(match (select_box, select_sphere) {
        (Some(b), _) => {
            let [x0, y0, z0, x1, y1, z1] = b[..] else {
                return Err(format!("--select-box: need 6 numbers, got {}", b.len()).into());
            };
            Some(Region::Box {
                min: [x0, y0, z0],
                max: [x1, y1, z1],
            })
        }
        (None, Some(s)) => {
            let [x, y, z, r] = s[..] else {
                return Err(format!("--select-sphere: need 4 numbers, got {}", s.len()).into());
            };
            Some(Region::Sphere {
                center: [x, y, z],
                radius: r,
            })
        }
        (None, None) => None,
    })
}

fn main() {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Dynamics {
            weights,
            input,
            output,
            seed,
            threads,
            precision,
        } => dynamics_cmd::run(&weights, &input, &output, seed, threads, precision),
        Command::Bench { steps, .. } if !(1..=bench::MAX_STEPS).contains(&steps) => {
            Err(format!("--steps {steps}: need 1..={} timed steps", bench::MAX_STEPS).into())
        }
        Command::Bench {
            weights,
            stage,
            particles,
            threads,
            steps,
            json,
            precision,
            kernel_set,
            transmittance_cutoff,
        } => match kernel_set.as_deref().map(|n| (n, KernelSet::from_name(n))) {
            Some((n, None)) => {
                Err(format!("--kernel-set {n}: expected avx512, avx2 or portable").into())
            }
            Some((_, Some(set))) if !set.supported() => Err(format!(
                "--kernel-set {}: CPU lacks {}",
                set.name(),
                set.requirement()
            )
            .into()),
            limit => {
                // Every stage the bench builds on this thread keeps this choice.
                let _kernels = match limit {
                    Some((_, Some(set))) => Some(KernelChoice::DEFAULT.with_fastest(set).enter()),
                    _ => None,
                };
                match stage.as_str() {
                    "dynamics" => bench::run(
                        &weights,
                        &particles.unwrap_or_else(|| vec![4096, 16384, 32768, 65536, 131072]),
                        threads,
                        steps,
                        json,
                        precision,
                    ),
                    "plan" => plan_bench::run(
                        &weights,
                        &particles.unwrap_or_else(|| plan_bench::DEFAULT_PARTICLES.to_vec()),
                        threads,
                        steps,
                        json,
                        precision,
                    ),
                    "control" => control_bench::run(
                        &weights,
                        &particles.unwrap_or_else(|| vec![control_bench::DEFAULT_PARTICLES]),
                        threads,
                        steps,
                        json,
                        precision,
                    ),
                    other => cli_vision::bench(
                        other,
                        &weights,
                        threads,
                        steps,
                        json,
                        precision,
                        transmittance_cutoff,
                    ),
                }
            }
        },
        Command::Plan {
            weights,
            set,
            output,
            goal,
            particles,
            deadline_ms,
            select_box,
            select_sphere,
            seed,
            threads,
            precision,
        } => region(select_box, select_sphere).and_then(|select| {
            plan_cmd::run(&plan_cmd::PlanArgs {
                weights: &weights,
                set: &set,
                output: &output,
                goal,
                particles,
                deadline_ms,
                select,
                seed,
                threads,
                precision,
            })
        }),
        Command::Edit {
            weights,
            episode,
            step,
            object,
            select_box,
            select_sphere,
            translate,
            rotate_z,
            delete,
            duplicate,
            horizon,
            particles,
            seed,
            threads,
            output,
        } => region(select_box, select_sphere).and_then(|region| {
            let edit = edit_of(translate, rotate_z, delete, duplicate)?;
            edit_cmd::run(&edit_cmd::EditArgs {
                weights: &weights,
                episode: &episode,
                step,
                object: object.as_deref(),
                region,
                edit,
                horizon,
                particles,
                seed,
                threads,
                output: &output,
            })
        }),
        Command::Inspect {
            weights,
            dataset,
            output,
            split,
            predicted,
            stride,
            max_snippets,
            k,
            thumbnails,
            particles,
            seed,
            threads,
        } => inspect_cmd::run(&inspect_cmd::InspectArgs {
            weights: &weights,
            dataset: &dataset,
            output: &output,
            split: &split,
            predicted,
            stride,
            max_snippets,
            k,
            thumbnails,
            particles,
            seed,
            threads,
        }),
        Command::Vision(v) => cli_vision::run(v),
    };
    if let Err(e) = result {
        eprintln!("hdvpd: error: {e}");
        std::process::exit(1);
    }
}
