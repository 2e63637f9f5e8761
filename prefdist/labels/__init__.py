"""Where preferences come from (oracles) and where they are kept (the label store)."""
