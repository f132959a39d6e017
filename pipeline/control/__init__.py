"""The force controller: control law, safety layer, sensor and arm blocks, linearisation, loop analysis and the design with its one judge."""
