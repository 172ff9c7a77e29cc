//! `surgmoe users add|list|remove`: the users and token hashes of the server's config file.

use crate::UsersCommand;

pub(crate) fn users(command: &UsersCommand) -> anyhow::Result<()> {
    use surgmoe_server::users::{ServerConfig, parse_role};
    match command {
        UsersCommand::Add { name, role, config } => {
            let role = parse_role(role)?;
            let mut file = ServerConfig::load(config)?;
            let token = file.add(name, role)?;
            file.save(config)?;
            eprintln!(
                "added {name} ({role:?}) to {}; the token is shown only now:",
                config.display()
            );
            println!("{token}");
        }
        UsersCommand::List { config } => {
            for user in ServerConfig::load(config)?.users {
                println!("{}\t{:?}", user.name, user.role);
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
