//! The RTDE server (port 30004): protocol v2 (V, v, O, I, S, P, U, M) with NOT_FOUND for unknown
//! fields, IN_USE for a second writer of an input, and outputs at each recipe's frequency, one
//! package per due recipe per controller cycle.

use tokio::io::{AsyncReadExt as _, AsyncWriteExt as _};
use tokio::net::TcpStream;

use super::controller::Controller;
use super::{CONTROLLER_VERSION, MAX_FREQUENCY_HZ, Shared};
use crate::rtde::{self, DataType, Recipe, Reply, Request, RtdeError, Value};

/// Why an RTDE connection ended.
#[derive(Debug, thiserror::Error)]
pub(super) enum ConnectionError {
    #[error("socket")]
    Io(#[from] std::io::Error),
    #[error("protocol")]
    Protocol(#[from] RtdeError),
}

struct OutputRecipe {
    recipe: Recipe,
    /// Controller cycles between packages (500 Hz / frequency).
    every_cycles: f64,
    next_due_cycle: f64,
}

pub(super) async fn serve_rtde(
    mut stream: TcpStream,
    shared: &Shared,
    connection: u64,
) -> Result<(), ConnectionError> {
    let mut buffer = Vec::with_capacity(4096);
    let mut read_chunk = vec![0u8; 4096];
    let mut outputs: Vec<OutputRecipe> = Vec::new();
    let mut inputs: Vec<Recipe> = Vec::new();
    let mut next_recipe_id = 1u8;
    let mut streaming = false;
    let mut cycles = shared.cycle.subscribe();
    let mut shutdown = shared.shutdown.subscribe();
    loop {
        let now_cycle = *cycles.borrow() as f64;
        tokio::select! {
            read = stream.read(&mut read_chunk) => {
                let n = read?;
                if n == 0 {
                    return Ok(());
                }
                buffer.extend_from_slice(&read_chunk[..n]);
                while let Some(frame) = rtde::split_frame(&buffer)? {
                    let len = frame.len;
                    let request = Request::decode(frame.code, frame.payload);
                    let reply = match request {
                        Ok(request) => handle_request(
                            request,
                            shared,
                            connection,
                            &mut outputs,
                            &mut inputs,
                            &mut next_recipe_id,
                            &mut streaming,
                            now_cycle,
                        ),
                        Err(error) => Some(text(&format!("malformed request: {error}"))),
                    };
                    buffer.drain(..len);
                    if let Some(reply) = reply {
                        stream.write_all(&reply.encode()?).await?;
                    }
                }
            }
            _ = shutdown.changed() => return Ok(()),
            changed = cycles.changed(), if streaming => {
                if changed.is_err() {
                    return Ok(()); // the controller stopped
                }
                let now = *cycles.borrow_and_update() as f64;
                if shared.outputs_frozen.load(std::sync::atomic::Ordering::Relaxed) {
                    // Fault injection: a half-open link (the socket stays, nothing arrives).
                    continue;
                }
                let mut packet = Vec::new();
                {
                    let controller = shared.controller();
                    for output in &mut outputs {
                        if now + 1e-9 < output.next_due_cycle {
                            continue;
                        }
                        // Late packages are skipped, as the controller does, never queued.
                        while output.next_due_cycle <= now + 1e-9 {
                            output.next_due_cycle += output.every_cycles;
                        }
                        let values: Option<Vec<Value>> = output
                            .recipe
                            .fields
                            .iter()
                            .map(|(name, _)| controller.output(name))
                            .collect();
                        if let Some(values) = values {
                            packet.extend(Reply::Data(output.recipe.pack(&values)?).encode()?);
                        }
                    }
                }
                if !packet.is_empty() {
                    stream.write_all(&packet).await?;
                }
            }
        }
    }
}

fn text(message: &str) -> Reply {
    Reply::Text {
        message: message.to_owned(),
        source: "ursim".to_owned(),
        level: rtde::TextLevel::Error as u8,
    }
}

#[allow(clippy::too_many_arguments)]
fn handle_request(
    request: Request,
    shared: &Shared,
    connection: u64,
    outputs: &mut Vec<OutputRecipe>,
    inputs: &mut Vec<Recipe>,
    next_recipe_id: &mut u8,
    streaming: &mut bool,
    now_cycle: f64,
) -> Option<Reply> {
    match request {
        Request::ProtocolVersion(version) => Some(Reply::ProtocolVersion {
            accepted: version == rtde::RTDE_PROTOCOL_VERSION,
        }),
        Request::ControllerVersion => {
            let (major, minor, bugfix, build) = CONTROLLER_VERSION;
            Some(Reply::ControllerVersion {
                major,
                minor,
                bugfix,
                build,
            })
        }
        Request::SetupOutputs {
            frequency_hz,
            names,
        } => {
            let controller = shared.controller();
            let types: Vec<String> = names
                .iter()
                .map(|name| {
                    controller
                        .output(name)
                        .map_or("NOT_FOUND", |value| value.data_type().name())
                        .to_owned()
                })
                .collect();
            let valid = frequency_hz > 0.0 && frequency_hz <= MAX_FREQUENCY_HZ;
            if !valid || names.is_empty() || types.iter().any(|t| t == "NOT_FOUND") || *streaming {
                return Some(Reply::SetupOutputs {
                    recipe_id: 0,
                    types,
                });
            }
            let recipe = Recipe {
                id: *next_recipe_id,
                fields: names
                    .into_iter()
                    .zip(types.iter().map(|t| DataType::from_name(t)))
                    .filter_map(|(name, data_type)| data_type.ok().map(|t| (name, t)))
                    .collect(),
            };
            *next_recipe_id = next_recipe_id.wrapping_add(1).max(1);
            let id = recipe.id;
            outputs.push(OutputRecipe {
                recipe,
                every_cycles: MAX_FREQUENCY_HZ / frequency_hz,
                next_due_cycle: now_cycle,
            });
            Some(Reply::SetupOutputs {
                recipe_id: id,
                types,
            })
        }
        Request::SetupInputs { names } => {
            let mut owners = shared.owners();
            let types: Vec<String> = names
                .iter()
                .map(|name| match Controller::input_type(name) {
                    None => "NOT_FOUND".to_owned(),
                    Some(_) if owners.get(name).is_some_and(|owner| *owner != connection) => {
                        "IN_USE".to_owned()
                    }
                    Some(data_type) => data_type.name().to_owned(),
                })
                .collect();
            if names.is_empty() || types.iter().any(|t| t == "NOT_FOUND" || t == "IN_USE") {
                return Some(Reply::SetupInputs {
                    recipe_id: 0,
                    types,
                });
            }
            for name in &names {
                owners.insert(name.clone(), connection);
            }
            let recipe = Recipe {
                id: *next_recipe_id,
                fields: names
                    .into_iter()
                    .filter_map(|name| Controller::input_type(&name).map(|t| (name, t)))
                    .collect(),
            };
            *next_recipe_id = next_recipe_id.wrapping_add(1).max(1);
            let id = recipe.id;
            inputs.push(recipe);
            Some(Reply::SetupInputs {
                recipe_id: id,
                types,
            })
        }
        Request::Start => {
            *streaming = !outputs.is_empty() || !inputs.is_empty();
            for output in outputs.iter_mut() {
                output.next_due_cycle = now_cycle;
            }
            Some(Reply::Start {
                accepted: *streaming,
            })
        }
        Request::Pause => {
            *streaming = false;
            Some(Reply::Pause { accepted: true })
        }
        Request::Data(payload) => {
            let recipe = payload
                .first()
                .and_then(|id| inputs.iter().find(|r| r.id == *id));
            match recipe.map(|recipe| (recipe, recipe.unpack(&payload))) {
                Some((recipe, Ok(values))) => {
                    let mut controller = shared.controller();
                    for ((name, _), value) in recipe.fields.iter().zip(values) {
                        controller.write_input(name, value);
                    }
                    None
                }
                Some((_, Err(error))) => Some(text(&format!("bad data package: {error}"))),
                None => Some(text("data package for an unknown input recipe")),
            }
        }
        Request::Text { .. } => None,
    }
}
