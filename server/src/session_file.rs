//! Reading recorded sessions back: validation with clear errors, tolerant reading of files
//! cut short by a crash, and `usmd recover`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::record::{FORMAT, SCENARIO_METADATA, SESSION_METADATA};

/// The first bytes of every MCAP file.
const MAGIC: &[u8] = b"\x89MCAP0\r\n";

#[derive(Debug, thiserror::Error)]
pub enum SessionFileError {
    #[error("{path}: {source}")]
    Io { path: String, source: std::io::Error },
    #[error("{path}: not an MCAP file (it does not start with the MCAP magic bytes)")]
    NotMcap { path: String },
    #[error("{path}: truncated before its first record: nothing can be read")]
    Empty { path: String },
    #[error("{path}: not a usm-sim recording ({reason}); it can be replayed raw (`usmd replay`) but not re-simulated")]
    Foreign { path: String, reason: String },
    #[error("{path}: recording format {found:?} is not supported by this usmd (it reads {FORMAT})")]
    Format { path: String, found: String },
    #[error("{path}: MCAP: {source}")]
    Mcap { path: String, source: mcap::McapError },
}

/// One recorded message, as it is in the file.
#[derive(Debug, Clone)]
pub struct RecordedMessage {
    pub topic: String,
    /// The protobuf message type (schema name), empty when the channel has no schema.
    pub schema: String,
    pub encoding: String,
    pub log_time_ns: u64,
    pub publish_time_ns: u64,
    pub data: Vec<u8>,
}

/// The record length limit of a small file (a compressed chunk may hold more than the file).
const MIN_RECORD_LIMIT: usize = 64 << 20;
/// The longest record read from any file.
const MAX_RECORD_BYTES: usize = 1 << 30;

/// A session file read into memory.
#[derive(Debug, Clone)]
pub struct RecordedSession {
    pub path: PathBuf,
    pub metadata: BTreeMap<String, BTreeMap<String, String>>,
    pub messages: Vec<RecordedMessage>,
    /// Why reading stopped before the end of a complete file (a crash cut it short).
    pub truncated: Option<String>,
}

impl RecordedSession {
    /// Read a file; a file cut short keeps everything before the damage (see `truncated`).
    pub fn read(path: &Path) -> Result<Self, SessionFileError> {
        let p = path.display().to_string();
        let bytes = std::fs::read(path).map_err(|source| SessionFileError::Io { path: p.clone(), source })?;
        if bytes.len() < MAGIC.len() || &bytes[..MAGIC.len()] != MAGIC {
            if bytes.len() < MAGIC.len() && MAGIC.starts_with(&bytes) && !bytes.is_empty() {
                return Err(SessionFileError::Empty { path: p });
            }
            return Err(SessionFileError::NotMcap { path: p });
        }
        // One pass with the sans-io reader and a record length limit: every length field of
        // a file is untrusted (a damaged or crafted one claims exabytes), and the crate's
        // `MessageStream` has no limit inside chunks: it allocated what a length said, and
        // the process aborted (found by the mutated-recordings test).
        use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader, LinearReaderOptions};
        let limit = bytes.len().clamp(MIN_RECORD_LIMIT, MAX_RECORD_BYTES);
        let mut reader = LinearReader::new_with_options(
            LinearReaderOptions::default().with_skip_end_magic(true).with_record_length_limit(limit),
        );
        let mut metadata = BTreeMap::new();
        let mut truncated = None;
        let mut messages = Vec::new();
        let mut schemas: BTreeMap<u16, String> = BTreeMap::new();
        let mut channels: BTreeMap<u16, (String, u16, String)> = BTreeMap::new();
        let mut fed = 0usize;
        while let Some(event) = reader.next_event() {
            let record = match event {
                Ok(LinearReadEvent::ReadRequest(n)) => {
                    let n = n.min(bytes.len() - fed);
                    reader.insert(n).copy_from_slice(&bytes[fed..fed + n]);
                    reader.notify_read(n);
                    fed += n;
                    continue;
                }
                Ok(LinearReadEvent::Record { data, opcode }) => mcap::parse_record(opcode, data),
                Err(e) => Err(e),
            };
            match record {
                Ok(mcap::records::Record::Metadata(m)) => {
                    metadata.insert(m.name, m.metadata);
                }
                Ok(mcap::records::Record::Schema { header, .. }) => {
                    schemas.insert(header.id, header.name);
                }
                Ok(mcap::records::Record::Channel(c)) => {
                    channels.insert(c.id, (c.topic, c.schema_id, c.message_encoding));
                }
                Ok(mcap::records::Record::Message { header, data }) => {
                    let Some((topic, schema_id, encoding)) = channels.get(&header.channel_id) else {
                        truncated = Some(format!("a message of unknown channel {}", header.channel_id));
                        break;
                    };
                    messages.push(RecordedMessage {
                        topic: topic.clone(),
                        schema: schemas.get(schema_id).cloned().unwrap_or_default(),
                        encoding: encoding.clone(),
                        log_time_ns: header.log_time,
                        publish_time_ns: header.publish_time,
                        data: data.into_owned(),
                    });
                }
                // The summary repeats schemas and channels; the data section ends here.
                Ok(mcap::records::Record::DataEnd(_)) => break,
                Ok(_) => {}
                Err(e) => {
                    truncated = Some(e.to_string());
                    break;
                }
            }
        }
        if metadata.is_empty() && messages.is_empty() && truncated.is_some() {
            return Err(SessionFileError::Empty { path: p });
        }
        Ok(Self { path: path.to_owned(), metadata, messages, truncated })
    }

    /// The scenario JSON and session facts of a usm-sim recording, or why this file is
    /// not one (foreign MCAP files can still be replayed raw).
    pub fn usm_session(&self) -> Result<(&str, &BTreeMap<String, String>), SessionFileError> {
        let path = self.path.display().to_string();
        let foreign = |reason: &str| SessionFileError::Foreign { path: path.clone(), reason: reason.to_owned() };
        let session = self.metadata.get(SESSION_METADATA).ok_or_else(|| foreign("no usm.session metadata record"))?;
        let format = session.get("format").map_or("", String::as_str);
        if format != FORMAT {
            return Err(SessionFileError::Format { path, found: format.to_owned() });
        }
        let json = self
            .metadata
            .get(SCENARIO_METADATA)
            .and_then(|m| m.get("json"))
            .ok_or_else(|| foreign("no usm.scenario metadata record"))?;
        if !self.messages.iter().any(|m| m.schema.starts_with("usm.v1.")) && !self.messages.is_empty() {
            return Err(foreign("no channel with a usm.v1 schema"));
        }
        Ok((json, session))
    }

    /// The recorded simulation id.
    pub fn sim_id(&self) -> Option<&str> {
        self.metadata.get(SESSION_METADATA).and_then(|m| m.get("sim_id")).map(String::as_str)
    }
}

/// What `usmd recover` did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Recovered {
    pub messages: usize,
    /// The damage the input ended with, if any.
    pub damage: Option<String>,
}

/// Rewrite a session file (complete, or cut short by a crash) into a complete, indexed one.
pub fn recover(input: &Path, output: &Path) -> Result<Recovered, SessionFileError> {
    let session = RecordedSession::read(input)?;
    let out = output.display().to_string();
    let mc = |source| SessionFileError::Mcap { path: out.clone(), source };
    let file = std::fs::File::create(output).map_err(|source| SessionFileError::Io { path: out.clone(), source })?;
    let mut w = mcap::WriteOptions::new()
        .compression(Some(mcap::Compression::Zstd))
        .library(format!("usmd {} (recover)", env!("CARGO_PKG_VERSION")))
        .profile("")
        .create(std::io::BufWriter::new(file))
        .map_err(mc)?;
    // The schemas come from the file itself: read them again with their bytes.
    let bytes =
        std::fs::read(input).map_err(|source| SessionFileError::Io { path: input.display().to_string(), source })?;
    let options = enumset::EnumSet::only(mcap::read::Options::IgnoreEndMagic);
    let mut channel_ids: BTreeMap<u16, u16> = BTreeMap::new();
    let mut count = 0usize;
    for (name, pairs) in &session.metadata {
        w.write_metadata(&mcap::records::Metadata { name: name.clone(), metadata: pairs.clone() }).map_err(mc)?;
    }
    let stream = mcap::MessageStream::new_with_options(&bytes, options).map_err(mc)?;
    for m in stream {
        let Ok(m) = m else { break };
        let id = match channel_ids.get(&m.channel.id) {
            Some(id) => *id,
            None => {
                let schema = match &m.channel.schema {
                    Some(s) => w.add_schema(&s.name, &s.encoding, &s.data).map_err(mc)?,
                    None => 0,
                };
                let id = w
                    .add_channel(schema, &m.channel.topic, &m.channel.message_encoding, &m.channel.metadata)
                    .map_err(mc)?;
                channel_ids.insert(m.channel.id, id);
                id
            }
        };
        let header = mcap::records::MessageHeader {
            channel_id: id,
            sequence: m.sequence,
            log_time: m.log_time,
            publish_time: m.publish_time,
        };
        w.write_to_known_channel(&header, &m.data).map_err(mc)?;
        count += 1;
    }
    w.finish().map_err(mc)?;
    Ok(Recovered { messages: count, damage: session.truncated })
}
