//! The `nesypr` command line: parses arguments and wires the library's parts, nothing more.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Result;
use clap::{Parser, Subcommand};
use nesypr::model::gguf::{GgufFile, Summary};

#[derive(Parser)]
#[command(
    version,
    about = "NeSyPr runtime: whole robot plans in one LM inference"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Print the architecture, tokenizer and tensor types of a GGUF model file.
    Inspect {
        /// The .gguf file (default model: assets/smollm2/SmolLM2-135M-Instruct.Q4_1.gguf).
        file: PathBuf,
    },
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
        )
        .with_writer(std::io::stderr)
        .init();
    match run(Cli::parse()) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> Result<ExitCode> {
    match cli.command {
        Command::Inspect { file } => {
            let gguf = GgufFile::open(&file)?;
            println!("{}", Summary::read(&gguf)?);
        }
    }
    Ok(ExitCode::SUCCESS)
}
