"""Tables and figures drawn from datasets."""
