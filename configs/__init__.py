"""The shipped YAML configs (package data): find them by name with `greenhouse_vision.resources.find_config`."""
