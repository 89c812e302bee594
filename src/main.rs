//! The `nesypr` command line: parses arguments and wires the library's parts, nothing more.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Result;
use clap::{Parser, Subcommand};
use nesypr::model::gguf::{GgufFile, Summary};
use nesypr::pddl;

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
    /// Run a plan on a PDDL problem: the first failing step and precondition, the
    /// sub-goals met. Exits 0 only for a valid plan that reaches the goal.
    Validate {
        domain: PathBuf,
        problem: PathBuf,
        /// One action per line: `(move a b)`, `move(a:t, b:t)` or `move a b`.
        plan: PathBuf,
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
        Command::Validate {
            domain,
            problem,
            plan,
        } => {
            let d = pddl::Domain::from_file(&domain)?;
            let p = pddl::Problem::from_file(&problem, &d)?;
            let task = pddl::GroundTask::new(&d, &p)?;
            let steps = pddl::read_plan(&plan)?;
            let v = task.validate(&steps, &plan.display().to_string());
            println!("{v}");
            if !v.valid() {
                return Ok(ExitCode::FAILURE);
            }
        }
    }
    Ok(ExitCode::SUCCESS)
}
