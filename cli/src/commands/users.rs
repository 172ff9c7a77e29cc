//! `surgmoe users add|list|remove`: the users and token hashes of the server's config file.

use crate::UsersCommand;

pub(crate) fn users(command: &UsersCommand) -> anyhow::Result<()> {
    use surgmoe_server::users::{ServerConfig, parse_role};
    match command {
        UsersCommand::Add {
            name,
            role,
            config,
            lifetime_days,
        } => {
            let role = parse_role(role)?;
            let mut file = ServerConfig::load(config)?;
            let token = file.add_for(name, role, *lifetime_days)?;
            file.save(config)?;
            eprintln!(
                "added {name} ({role:?}) to {}; the token is shown only now:",
                config.display()
            );
            println!("{token}");
        }
        UsersCommand::List { config } => {
            let now = surgmoe_server::users::unix_now_s();
            for user in ServerConfig::load(config)?.users {
                let expiry = match user.expires_at_s {
                    None => "never expires (issued before tokens expired)".to_owned(),
                    Some(at) if at <= now => "EXPIRED".to_owned(),
                    Some(at) => format!("expires in {} days", (at - now) / 86_400),
                };
                println!("{}\t{:?}\t{expiry}", user.name, user.role);
            }
        }
        UsersCommand::Remove { name, config } => {
            let mut file = ServerConfig::load(config)?;
            file.remove(name)?;
            file.save(config)?;
            eprintln!("removed {name} from {}", config.display());
        }
    }
    Ok(())
}
