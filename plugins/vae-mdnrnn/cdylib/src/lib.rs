//! The `vae-mdnrnn` world model exported as a plugin library.
wm_abi::export_plugins!(wm_vae_mdnrnn::PLUGINS);
