//! Reading recorded sessions (MCAP files written by `usmd`): the recorded states, decoded.
//! A file cut short by a crash is read up to the damage.

use std::path::Path;

use usm_proto::v1;
use usm_proto::Message;

use crate::ClientError;

/// The states of a recording in file order, and whether the file was cut short.
pub fn read_states(path: &Path) -> Result<(Vec<v1::State>, bool), ClientError> {
    let what = path.display().to_string();
    let bytes = std::fs::read(path).map_err(|e| ClientError::Usage(format!("{what}: {e}")))?;
    if !bytes.starts_with(b"\x89MCAP0\r\n") {
        return Err(ClientError::Usage(format!("{what}: not an MCAP file")));
    }
    let stream =
        mcap::MessageStream::new_with_options(&bytes, enumset::EnumSet::only(mcap::read::Options::IgnoreEndMagic))
            .map_err(|e| ClientError::Usage(format!("{what}: {e}")))?;
    let mut states = Vec::new();
    for m in stream {
        let Ok(m) = m else { return Ok((states, true)) };
        if m.channel.topic.ends_with("/state") && m.channel.schema.as_ref().is_some_and(|s| s.name == "usm.v1.State") {
            let s = v1::State::decode(&*m.data)
                .map_err(|e| ClientError::Decode { what: "state", reason: e.to_string() })?;
            states.push(s);
        }
    }
    Ok((states, false))
}
