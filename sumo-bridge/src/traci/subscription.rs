//! Subscription response blocks: what a subscribe reply and a step reply carry.
//!
//! A variable block (0xE0-0xEF) is `[hdr][id][string object][u8 n]` then n times
//! `[var][u8 status][typed value]`; a context block (0x90-0x9F) is `[hdr][id][string ego]
//! [u8 domain][u8 n][i32 objects]` then per object its id and n such variables. SUMO
//! writes both with the extended header; each is parsed within its own length.

use super::codec::Reader;
use super::constants::{is_context_response, is_variable_response, status};
use super::value::Value;
use super::{Result, TraciError};

/// One variable of a subscription block: id, and the value or SUMO's error text.
pub type VarResult = (u8, std::result::Result<Value, String>);

/// One subscription block from a subscribe reply or a step reply.
#[derive(Debug, Clone, PartialEq)]
pub struct SubscriptionResult {
    /// Response id (subscribe command id + 0x10).
    pub response_id: u8,
    /// The subscribed object (the ego for a context subscription).
    pub object_id: String,
    /// Variable values (empty for a context block: see `context`).
    pub values: Vec<VarResult>,
    /// For a context block (0x90-0x9F): the objects around the ego.
    pub context: Option<ContextResult>,
}

impl SubscriptionResult {
    /// The value of variable `var`, if present and not an error.
    pub fn get(&self, var: u8) -> Option<&Value> {
        self.values
            .iter()
            .find(|(v, _)| *v == var)
            .and_then(|(_, r)| r.as_ref().ok())
    }
}

/// The body of a context subscription block.
#[derive(Debug, Clone, PartialEq)]
pub struct ContextResult {
    /// Domain of the objects (e.g. 0xA4 for vehicles).
    pub domain: u8,
    /// Objects in range, the ego included.
    pub objects: Vec<ContextObject>,
}

/// One object in a context block.
#[derive(Debug, Clone, PartialEq)]
pub struct ContextObject {
    /// Its id.
    pub id: String,
    /// Its variables.
    pub values: Vec<VarResult>,
}

impl Reader<'_> {
    /// One subscription block (variable 0xE0-0xEF or context 0x90-0x9F), bounded by its
    /// own length so the reader ends up right after it.
    pub fn subscription(&mut self) -> Result<SubscriptionResult> {
        let (response_id, mut body) = self.command()?;
        let object_id = body.string_owned()?;
        let result = if is_variable_response(response_id) {
            let n = body.u8()?;
            SubscriptionResult {
                response_id,
                object_id,
                values: body.var_results(n)?,
                context: None,
            }
        } else if is_context_response(response_id) {
            let domain = body.u8()?;
            let n = body.u8()?;
            let count = body.count(4)?;
            let mut objects = Vec::with_capacity(count);
            for _ in 0..count {
                let id = body.string_owned()?;
                let values = body.var_results(n)?;
                objects.push(ContextObject { id, values });
            }
            SubscriptionResult {
                response_id,
                object_id,
                values: Vec::new(),
                context: Some(ContextResult { domain, objects }),
            }
        } else {
            return Err(TraciError::Malformed(format!(
                "0x{response_id:02x} is not a subscription response id"
            )));
        };
        if !body.is_empty() {
            tracing::debug!(
                response_id,
                trailing = body.remaining(),
                "ignoring trailing bytes in a subscription block"
            );
        }
        Ok(result)
    }

    /// `n` times `[var][u8 status][typed value]`; a non-OK status carries an error string.
    fn var_results(&mut self, n: u8) -> Result<Vec<VarResult>> {
        let mut out = Vec::with_capacity(usize::from(n));
        for _ in 0..n {
            let var = self.u8()?;
            let st = self.u8()?;
            let value = self.value()?;
            let entry = if st == status::OK {
                Ok(value)
            } else {
                match value {
                    Value::String(s) => Err(s),
                    other => Err(format!("status 0x{st:02x}: {other:?}")),
                }
            };
            out.push((var, entry));
        }
        Ok(out)
    }
}

/// A step reply after its status: `i32 N` and N subscription blocks.
pub fn parse_step_results(r: &mut Reader<'_>) -> Result<Vec<SubscriptionResult>> {
    // A block is at least a 2-byte header and a 4-byte object id length.
    let n = r.count(6)?;
    let mut out = Vec::with_capacity(n);
    for _ in 0..n {
        out.push(r.subscription()?);
    }
    Ok(out)
}
