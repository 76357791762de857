"""Contact physics, independent of how particles are stored: the contact laws as a table
(:mod:`~jaxbreak.physics.laws`), the response every contact stage shares
(:mod:`~jaxbreak.physics.response`), and the narrow phases — planes
(:mod:`~jaxbreak.physics.planes`), triangle meshes (:mod:`~jaxbreak.physics.meshes`),
particle pairs (:mod:`~jaxbreak.physics.pair_geometry`) on the exact geometry of
:mod:`~jaxbreak.physics.narrowphase` with the padded polyhedron features of
:mod:`~jaxbreak.physics.features`."""
