//! `hdvpd-export`: writes runtime weights — random initialization now, trainer
//! checkpoint conversion (`convert`) with the trainer.

use std::collections::HashMap;
use std::path::PathBuf;

use clap::{Parser, Subcommand};
use hdvpd_runtime::config::{ModelConfig, Preset, Variant};
use hdvpd_runtime::{StorageDtype, Weights};

#[derive(Parser)]
#[command(name = "hdvpd-export", version, about = "Write HD-VPD runtime weights")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Randomly initialized weights, with the trainer's initialization rules.
    Init {
        #[arg(long, default_value = "paper")]
        preset: String,
        #[arg(long, default_value = "interlacer")]
        variant: String,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long, default_value = "f16")]
        dtype: String,
        #[arg(short, long)]
        output: PathBuf,
    },
    /// A trainer checkpoint → runtime weights, validated, with a conversion-error report.
    Convert(hdvpd_export::convert::ConvertArgs),
}

fn run(cli: Cli) -> Result<(), Box<dyn std::error::Error>> {
    match cli.command {
        Command::Init {
            preset,
            variant,
            seed,
            dtype,
            output,
        } => {
            let preset: Preset = preset.parse()?;
            let variant: Variant = variant.parse()?;
            let dtype: StorageDtype = dtype.parse()?;
            let config = ModelConfig::preset(preset, variant);
            let w = Weights::init(&config, seed, true);
            let mut meta = HashMap::new();
            meta.insert("hdvpd_source".to_string(), format!("init seed {seed}"));
            w.save(&output, dtype, &meta)?;
            // Re-load: what we wrote must validate.
            Weights::load(&output)?;
            let params = hdvpd_runtime::schema::parameter_count(&config);
            let bytes = std::fs::metadata(&output)?.len();
            println!(
                "wrote {}: {} {}, {params} parameters, {bytes} bytes, {dtype:?}",
                output.display(),
                variant.name(),
                match preset {
                    Preset::Paper => "paper",
                    Preset::Small => "small",
                },
            );
            Ok(())
        }
        Command::Convert(args) => Ok(hdvpd_export::convert::run(&args)?),
    }
}

fn main() {
    if let Err(e) = run(Cli::parse()) {
        eprintln!("hdvpd-export: error: {e}");
        std::process::exit(1);
    }
}
