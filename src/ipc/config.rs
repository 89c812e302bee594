//! The daemon's config file (TOML): which bundles it serves, where their banks live, and the
//! limits of its services and queues. Every limit is fixed at start: nothing grows at run
//! time (docs/ipc.md lists what each bounds).

use std::path::{Path, PathBuf};

use serde::Deserialize;

use super::IpcError;
use crate::model::device::Backend;

/// `nesypr serve --config FILE`. Relative paths are relative to the config file's folder.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DaemonConfig {
    /// The root of the service names (`<instance>/plan`, ...): daemons with different
    /// instances never see each other.
    #[serde(default = "default_instance")]
    pub instance: String,
    /// Bundle folders (models/NAME); each serves the domains it was trained on.
    pub bundles: Vec<PathBuf>,
    /// Folder of the bank files, one `<bundle name>.bank` per bundle (created if missing).
    pub banks_dir: PathBuf,
    /// Decoding constraint: `none`, `grammar` or `applicable` (DESIGN.md D5).
    #[serde(default = "default_constrain")]
    pub constrain: String,
    /// Contrastive-planning ablation (docs/decode.md), `full` is the paper's method.
    #[serde(default = "default_ablation")]
    pub ablation: String,
    #[serde(default = "default_threads")]
    pub threads: usize,
    /// Most tokens generated for one plan.
    #[serde(default = "default_max_plan_tokens")]
    pub max_plan_tokens: usize,
    /// Most actions of one plan (none: only the token limit).
    #[serde(default)]
    pub max_actions: Option<usize>,
    /// Where the model runs: `cpu` (our kernels) or `cuda[:N]` (a build with
    /// `--features cuda`, docs/device.md), as `nesypr plan --device`.
    #[serde(default = "default_device")]
    pub device: String,
    /// Draft tokens per decoding pass (docs/decode.md, "Drafts"); none: the device's
    /// default (0 on the CPU, 6 on a GPU).
    #[serde(default)]
    pub max_draft: Option<usize>,
    /// Plan requests waiting for the planner; one more is answered `Busy`.
    #[serde(default = "default_queue")]
    pub queue: usize,
    /// Feedback waiting for the planner; one more is acknowledged `Busy`.
    #[serde(default = "default_feedback_queue")]
    pub feedback_queue: usize,
    /// Client processes (perception and executors) the services admit at once.
    #[serde(default = "default_max_clients")]
    pub max_clients: usize,
    /// Requests one client may have in flight.
    #[serde(default = "default_requests_per_client")]
    pub requests_per_client: usize,
    /// Seconds between sweeps for dead client processes (their ports are released).
    #[serde(default = "default_cleanup_interval")]
    pub cleanup_interval_s: u64,
}

fn default_instance() -> String {
    "nesypr".into()
}
fn default_device() -> String {
    "cpu".into()
}
fn default_constrain() -> String {
    "grammar".into()
}
fn default_ablation() -> String {
    "full".into()
}
fn default_threads() -> usize {
    2
}
fn default_max_plan_tokens() -> usize {
    256
}
fn default_queue() -> usize {
    8
}
fn default_feedback_queue() -> usize {
    64
}
fn default_max_clients() -> usize {
    16
}
fn default_requests_per_client() -> usize {
    2
}
fn default_cleanup_interval() -> u64 {
    5
}

impl DaemonConfig {
    /// Reads and checks a config file; relative paths become relative to its folder.
    pub fn read(path: &Path) -> Result<Self, IpcError> {
        let text = std::fs::read_to_string(path).map_err(|source| IpcError::Io {
            path: path.into(),
            source,
        })?;
        Self::parse(&text, path)
    }

    /// Parses config text; `path` names the file in errors and anchors relative paths.
    pub fn parse(text: &str, path: &Path) -> Result<Self, IpcError> {
        let bad = |msg: String| IpcError::Config {
            path: path.into(),
            msg,
        };
        let mut c: DaemonConfig = toml::from_str(text).map_err(|e| bad(e.to_string()))?;
        let base = path.parent().unwrap_or(Path::new("."));
        for b in &mut c.bundles {
            *b = base.join(&*b);
        }
        c.banks_dir = base.join(&c.banks_dir);
        if c.bundles.is_empty() {
            return Err(bad(
                "`bundles` is empty, expected at least one bundle folder".into(),
            ));
        }
        for (name, v) in [
            ("queue", c.queue),
            ("feedback_queue", c.feedback_queue),
            ("max_clients", c.max_clients),
            ("requests_per_client", c.requests_per_client),
            ("threads", c.threads),
            ("max_plan_tokens", c.max_plan_tokens),
        ] {
            if v == 0 {
                return Err(bad(format!("`{name}` is 0, expected at least 1")));
            }
        }
        // iceoryx2's event ids and port tables: keep the totals small and fixed.
        if c.max_clients > 200 {
            return Err(bad(format!(
                "`max_clients` is {}, the limit is 200",
                c.max_clients
            )));
        }
        if c.cleanup_interval_s == 0 {
            return Err(bad(
                "`cleanup_interval_s` is 0, expected seconds >= 1".into()
            ));
        }
        super::services::check_instance(&c.instance).map_err(|e| bad(e.to_string()))?;
        c.backend().map_err(bad)?;
        Ok(c)
    }

    /// The parsed `device`.
    pub fn backend(&self) -> Result<Backend, String> {
        self.device.parse().map_err(|_| {
            format!(
                "`device` is \"{}\", expected \"cpu\", \"cuda\" or \"cuda:N\"",
                self.device
            )
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_and_relative_paths() {
        let c = DaemonConfig::parse(
            "bundles = [\"models/minecraft\"]\nbanks_dir = \"/var/lib/nesypr\"\n",
            Path::new("/etc/nesypr/serve.toml"),
        )
        .unwrap();
        assert_eq!(c.instance, "nesypr");
        assert_eq!(c.bundles, [PathBuf::from("/etc/nesypr/models/minecraft")]);
        assert_eq!(c.banks_dir, PathBuf::from("/var/lib/nesypr"));
        assert_eq!((c.queue, c.max_clients), (8, 16));
    }

    #[test]
    fn bad_configs_say_what_is_wrong() {
        let p = Path::new("serve.toml");
        let e = DaemonConfig::parse("bundles = []\nbanks_dir = \"b\"\n", p).unwrap_err();
        assert!(e.to_string().contains("`bundles` is empty"), "{e}");
        let e = DaemonConfig::parse("bundles = [\"m\"]\nbanks_dir = \"b\"\nqueue = 0\n", p)
            .unwrap_err();
        assert!(e.to_string().contains("`queue` is 0"), "{e}");
        let e =
            DaemonConfig::parse("bundles = [\"m\"]\nbanks_dir = \"b\"\nqeue = 3\n", p).unwrap_err();
        assert!(e.to_string().contains("unknown field `qeue`"), "{e}");
        let e = DaemonConfig::parse(
            "bundles = [\"m\"]\nbanks_dir = \"b\"\ninstance = \"a b\"\n",
            p,
        )
        .unwrap_err();
        assert!(e.to_string().contains("instance"), "{e}");
        let e = DaemonConfig::parse(
            "bundles = [\"m\"]\nbanks_dir = \"b\"\ndevice = \"gpu\"\n",
            p,
        )
        .unwrap_err();
        assert!(e.to_string().contains("expected \"cpu\", \"cuda\""), "{e}");
        let c = DaemonConfig::parse(
            "bundles = [\"m\"]\nbanks_dir = \"b\"\ndevice = \"cuda:1\"\n",
            p,
        )
        .unwrap();
        assert_eq!(
            (c.backend().unwrap(), c.max_draft),
            (Backend::Cuda(1), None)
        );
    }
}
