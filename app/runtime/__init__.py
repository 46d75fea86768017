"""What runs: the simulation loop of a session (:mod:`.loop`), the sessions of a
process (:mod:`.sessions`) and the worker processes (:mod:`.workers`)."""
