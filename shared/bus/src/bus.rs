//! The per-process bus handle: an iceoryx2 node plus the run prefix.

use crate::error::{BusError, ipc};
use iceoryx2::prelude::*;
use iceoryx2::service::attribute::{AttributeKey, AttributeValue, AttributeVerifier};
use iceoryx2::service::port_factory::{event, publish_subscribe};
use nfslam_msgs::TopicInfo;
use std::path::PathBuf;
use std::time::Duration;

/// iceoryx2 service flavour used everywhere: inter-process, shared memory.
pub(crate) type Ipc = ipc::Service;
/// The iceoryx2 payload marker of a topic.
pub(crate) type Fb<T> = iceoryx2::prelude::Flatbuffer<T>;
/// Opened pub/sub service of a topic.
pub(crate) type PubSubService<T> = publish_subscribe::PortFactory<Ipc, Fb<T>, ()>;

/// Largest buffer a reader may ask for (the recorder asks for it; services use less).
pub const MAX_READER_BUFFER: usize = 16;

/// Attribute key holding the schema version of a topic's service.
const VERSION_KEY: &str = "nfslam.schema_version";
/// Attribute key holding the schema name of a topic's service.
const SCHEMA_KEY: &str = "nfslam.schema";

/// Sizing and backpressure of one topic.
#[derive(Clone, Debug)]
pub struct TopicOptions {
    /// Messages a subscriber can hold before its publisher waits.
    pub subscriber_buffer: usize,
    /// Initial shared-memory size reserved for one message (grows by powers of two).
    pub initial_message_bytes: usize,
    /// How long a publisher waits for a full subscriber buffer before dropping that copy.
    pub delivery_timeout: Duration,
    /// Maximum subscribers of the topic (recorder, replay, services).
    pub max_subscribers: usize,
    /// Maximum publishers of the topic.
    pub max_publishers: usize,
}

impl TopicOptions {
    /// Defaults sized for the topic: large buffers for image topics.
    pub fn for_topic(info: &TopicInfo) -> Self {
        let initial_message_bytes = match info.name {
            "stereo_frame" => 1 << 20,
            "frame_features" => 1 << 20,
            "map_update" => 1 << 20,
            // A keyframe's features and observations: 15-20 KB on the small sim street.
            "keyframe_update" => 64 << 10,
            // Object messages carry meshes (a fit's marching-cubes mesh at the default
            // resolution is 100-200 KB); a larger one grows the buffer (with a warning).
            "shape_job" | "shape_result" | "object_update" => 256 << 10,
            _ => 16 << 10,
        };
        Self {
            subscriber_buffer: 8,
            initial_message_bytes,
            delivery_timeout: Duration::from_secs(10),
            max_subscribers: 8,
            // Every process of a run publishes heartbeats (services, shape workers,
            // launcher tools); data topics have one producer, two during a handover.
            max_publishers: if info.name == "health" { 32 } else { 4 },
        }
    }
}

/// One process's connection to the bus of a run.
pub struct Bus {
    pub(crate) node: Node<Ipc>,
    prefix: String,
    schema_dir: PathBuf,
    incarnation: u64,
    lane: u64,
}

impl std::fmt::Debug for Bus {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Bus").field("prefix", &self.prefix).finish()
    }
}

impl Bus {
    /// Joins the bus of the run `prefix` as node `node_name` (e.g. `recorder`).
    pub fn new(prefix: &str, node_name: &str) -> Result<Self, BusError> {
        if prefix.is_empty() || prefix.contains(char::is_whitespace) {
            return Err(BusError::InvalidName {
                name: prefix.into(),
                reason: "a run prefix must be non-empty and without spaces".into(),
            });
        }
        let name = NodeName::new(node_name).map_err(|e| BusError::InvalidName {
            name: node_name.into(),
            reason: format!("{e:?}"),
        })?;
        let incarnation = match std::env::var(nfslam_msgs::INCARNATION_ENV) {
            Err(_) => 0,
            Ok(v) => v
                .parse::<u64>()
                .ok()
                .filter(|&k| k < 1 << (64 - nfslam_msgs::INCARNATION_SHIFT))
                .ok_or_else(|| BusError::InvalidName {
                    name: format!("{}={v}", nfslam_msgs::INCARNATION_ENV),
                    reason: "the incarnation must be a small non-negative integer".into(),
                })?,
        };
        set_log_level_from_env_or(LogLevel::Error);
        let node = NodeBuilder::new()
            .name(&name)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<Ipc>()
            .map_err(|e| ipc("create node", node_name, e))?;
        let schema_dir = std::env::temp_dir().join("nfslam-schemas");
        Ok(Self {
            node,
            prefix: prefix.to_string(),
            schema_dir,
            incarnation,
            lane: 0,
        })
    }

    /// Joins like [`Bus::new`] in `lane` (see [`nfslam_msgs::LANE_SHIFT`]): for processes of
    /// one kind that publish on the same topic (shape worker `k` joins in lane `k + 1`).
    pub fn with_lane(prefix: &str, node_name: &str, lane: u64) -> Result<Self, BusError> {
        if lane >= nfslam_msgs::LANES {
            return Err(BusError::InvalidName {
                name: format!("{node_name} lane {lane}"),
                reason: format!("a lane must be below {}", nfslam_msgs::LANES),
            });
        }
        let mut bus = Self::new(prefix, node_name)?;
        bus.lane = lane;
        Ok(bus)
    }

    /// This process's lane (0 unless joined with [`Bus::with_lane`]).
    pub fn lane(&self) -> u64 {
        self.lane
    }

    /// This process's incarnation in the run (0, or the restart count the launcher passed in
    /// `NFSLAM_INCARNATION`); its publishers number messages from
    /// [`nfslam_msgs::first_seq`]`(incarnation, lane)`.
    pub fn incarnation(&self) -> u64 {
        self.incarnation
    }

    /// The run prefix.
    pub fn prefix(&self) -> &str {
        &self.prefix
    }

    /// Full iceoryx2 service name of a topic in this run.
    pub fn service_name(&self, topic: &str) -> String {
        format!("{}/{}", self.prefix, topic)
    }

    /// Writes (once) the binary schema of a topic and returns its absolute path.
    fn schema_file(&self, info: &TopicInfo) -> Result<FilePath, BusError> {
        let path = self.schema_dir.join(format!(
            "{}-v{}-{:016x}.bfbs",
            info.name,
            info.version,
            nfslam_msgs::fingerprint(info.bfbs)
        ));
        if std::fs::read(&path).ok().as_deref() != Some(info.bfbs) {
            let err = |source| BusError::SchemaFile {
                path: path.clone(),
                source,
            };
            std::fs::create_dir_all(&self.schema_dir).map_err(err)?;
            let tmp = path.with_extension(format!("tmp{}", std::process::id()));
            std::fs::write(&tmp, info.bfbs).map_err(err)?;
            std::fs::rename(&tmp, &path).map_err(err)?;
        }
        FilePath::new(path.as_os_str().as_encoded_bytes()).map_err(|e| BusError::InvalidName {
            name: path.display().to_string(),
            reason: format!("{e:?}"),
        })
    }

    /// Opens or creates the pub/sub service of a topic, checking its schema version.
    pub(crate) fn pubsub<T: std::fmt::Debug>(
        &self,
        info: &TopicInfo,
        opts: &TopicOptions,
    ) -> Result<PubSubService<T>, BusError> {
        let name = self.service_name(info.name);
        let service_name = ServiceName::new(&name).map_err(|e| BusError::InvalidName {
            name: name.clone(),
            reason: format!("{e:?}"),
        })?;
        let key = |k: &str| AttributeKey::new(k.as_bytes()).expect("static attribute key is valid");
        let value = |v: &str| AttributeValue::new(v.as_bytes()).expect("attribute value is short");
        let version = info.version.to_string();
        let verifier = AttributeVerifier::new()
            .require(&key(VERSION_KEY), &value(&version))
            .and_then(|v| v.require(&key(SCHEMA_KEY), &value(info.schema_name)))
            .map_err(|e| ipc("define attributes", &name, e))?;
        let schema = self.schema_file(info)?;
        let builder = self
            .node
            .service_builder(&service_name)
            .publish_subscribe::<Fb<T>>()
            .flatbuffer_schema_path(&schema)
            .enable_safe_overflow(false)
            .subscriber_max_buffer_size(opts.subscriber_buffer.max(MAX_READER_BUFFER))
            .history_size(0)
            .max_subscribers(opts.max_subscribers)
            .max_publishers(opts.max_publishers)
            .max_nodes(opts.max_subscribers + opts.max_publishers + 2);
        match builder.open_or_create_with_attributes(&verifier) {
            Ok(s) => Ok(s),
            Err(e) => {
                let detail = format!("{e:?}");
                if detail.contains("IncompatibleAttributes")
                    || detail.contains("IncompatiblePayload")
                    || detail.contains("IncompatibleTypes")
                {
                    Err(BusError::SchemaVersion {
                        topic: info.name.into(),
                        schema: info.schema_name.into(),
                        ours: info.version,
                        detail,
                    })
                } else {
                    Err(ipc("open pub/sub service", &name, e))
                }
            }
        }
    }

    /// Opens or creates the wake-up event service of a topic.
    pub(crate) fn event(&self, info: &TopicInfo) -> Result<event::PortFactory<Ipc>, BusError> {
        self.event_named(&format!("{}/event", self.service_name(info.name)))
    }

    /// Opens or creates the run-wide wake-up event, notified after every publish of the run.
    pub(crate) fn wake_event(&self) -> Result<event::PortFactory<Ipc>, BusError> {
        self.event_named(&format!("{}/wake", self.prefix))
    }

    fn event_named(&self, name: &str) -> Result<event::PortFactory<Ipc>, BusError> {
        let name = name.to_string();
        let service_name = ServiceName::new(&name).map_err(|e| BusError::InvalidName {
            name: name.clone(),
            reason: format!("{e:?}"),
        })?;
        self.node
            .service_builder(&service_name)
            .event()
            .max_listeners(32)
            .max_notifiers(64)
            .max_nodes(64)
            .open_or_create()
            .map_err(|e| ipc("open event service", &name, e))
    }
}

/// Removes the shared-memory resources left behind by dead processes (e.g. after `kill -9`).
/// Returns (cleaned, failed) node counts.
pub fn cleanup_dead_nodes() -> (u64, u64) {
    set_log_level_from_env_or(LogLevel::Error);
    let config = iceoryx2::config::Config::global_config();
    let mut cleaned = 0;
    let mut failed = 0;
    let _ = Node::<Ipc>::list(config, |state| {
        if let NodeState::Dead(view) = state {
            match view.blocking_remove_stale_resources(Duration::from_secs(1)) {
                Ok(()) => cleaned += 1,
                Err(_) => failed += 1,
            }
        }
        CallbackProgression::Continue
    });
    (cleaned, failed)
}

/// Number of iceoryx2 nodes whose process died without cleaning up.
pub fn dead_node_count() -> usize {
    set_log_level_from_env_or(LogLevel::Error);
    let config = iceoryx2::config::Config::global_config();
    let mut dead = 0;
    let _ = Node::<Ipc>::list(config, |state| {
        if matches!(state, NodeState::Dead(_)) {
            dead += 1;
        }
        CallbackProgression::Continue
    });
    dead
}
