//! The daemon's planner: the runtimes of the bundles it serves (`runtime::Runtime`, one per
//! bundle, each with its bank file `<banks_dir>/<bundle name>.bank`), and the domains they
//! were trained on, parsed once so that requests can be checked against them.

use crate::pddl::{Domain, Problem};
use crate::runtime::{Runtime, RuntimeError, RuntimeOptions};
use crate::train::TrainConfig;

use tracing::info;

use super::config::DaemonConfig;
use super::daemon::{Planned, Planner};

/// The served bundles, loaded and warmed up (each domain's knowledge prefix prefilled).
pub struct Bundles {
    runtimes: Vec<Runtime>,
    domains: Vec<Domain>,
    /// For each domain, the runtime that serves it.
    owner: Vec<usize>,
}

impl Bundles {
    /// Opens every bundle of the config with its bank file; the error says which failed.
    pub fn open(cfg: &DaemonConfig) -> Result<Self, String> {
        let constrain = cfg
            .constrain
            .parse()
            .map_err(|e| format!("constrain: {e}"))?;
        let ablation = cfg.ablation.parse().map_err(|e| format!("ablation: {e}"))?;
        std::fs::create_dir_all(&cfg.banks_dir)
            .map_err(|e| format!("cannot create {}: {e}", cfg.banks_dir.display()))?;
        let mut b = Bundles {
            runtimes: Vec::new(),
            domains: Vec::new(),
            owner: Vec::new(),
        };
        for dir in &cfg.bundles {
            let err = |e: &dyn std::fmt::Display| format!("{}: {e}", dir.display());
            let manifest = crate::bundle::Manifest::read(dir).map_err(|e| err(&e))?;
            let train: TrainConfig =
                toml::from_str(&manifest.training.config).map_err(|e| err(&e))?;
            let opts = RuntimeOptions {
                banks: Some(cfg.banks_dir.join(format!("{}.bank", train.name))),
                constrain,
                ablation,
                threads: cfg.threads,
                max_plan_tokens: cfg.max_plan_tokens,
                max_actions: cfg.max_actions,
                device: cfg.backend()?,
                max_draft: cfg.max_draft,
                ..RuntimeOptions::default()
            };
            let rt = Runtime::open(dir, opts).map_err(|e| err(&e))?;
            info!(
                bundle = %dir.display(),
                bank_seq = rt.banks().map_or(0, |b| b.seq()),
                "bundle ready"
            );
            for d in &train.domains {
                let path = crate::assets::dir().join(&d.domain);
                let domain = Domain::from_file(&path).map_err(|e| err(&e))?;
                if b.domains.iter().any(|k| k.name == domain.name) {
                    return Err(err(&format!(
                        "domain `{}` is served by another bundle already",
                        domain.name
                    )));
                }
                b.domains.push(domain);
                b.owner.push(b.runtimes.len());
            }
            b.runtimes.push(rt);
        }
        Ok(b)
    }
}

impl Planner for Bundles {
    fn domains(&self) -> &[Domain] {
        &self.domains
    }

    fn plan(&mut self, task_id: u64, domain: usize, problem: &Problem) -> Result<Planned, String> {
        let rt = &mut self.runtimes[self.owner[domain]];
        let o = rt
            .plan(task_id, &self.domains[domain], problem)
            .map_err(|e| e.to_string())?;
        let goal_reached = o.success();
        Ok(Planned {
            actions: o.actions,
            tokens_in: o.tokens_in,
            tokens_out: o.tokens_out,
            steps_applicable: o.validation.applied,
            goals_met: o.validation.goals_met(),
            goals_total: o.validation.goals.len(),
            goal_reached,
            prefill: o.latency.ground + o.latency.prefill,
            reconstruct: o.latency.reconstruct,
            decode: o.latency.decode,
        })
    }

    fn feedback(&mut self, task_id: u64, success: bool) -> Result<Option<u64>, String> {
        for rt in &mut self.runtimes {
            match rt.feedback(task_id, success) {
                Ok(report) => return Ok(Some(report.seq)),
                Err(RuntimeError::UnknownTask { .. }) => continue,
                Err(e) => return Err(e.to_string()),
            }
        }
        Ok(None)
    }
}

#[cfg(all(test, not(feature = "cuda")))]
mod tests {
    use super::*;

    /// A build without CUDA refuses a config that asks for the GPU, and says how to rebuild.
    #[test]
    fn a_cuda_config_on_a_cpu_build_says_how_to_rebuild() {
        let dir = tempfile::tempdir().unwrap();
        let bundle = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("models/minecraft");
        let text = format!(
            "bundles = [{:?}]\nbanks_dir = {:?}\ndevice = \"cuda\"\n",
            bundle,
            dir.path()
        );
        let cfg = DaemonConfig::parse(&text, &dir.path().join("serve.toml")).unwrap();
        let e = Bundles::open(&cfg).err().expect("refused");
        assert!(e.contains("--features cuda"), "{e}");
    }
}
