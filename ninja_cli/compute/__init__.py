"""Where jobs run: local process pools or Ray (`executors`) and the worker-side set-up (`workers`).
Imports nothing of the project but `errors` and `config`."""
