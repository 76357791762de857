"""Which contacts the narrow phase evaluates: fixed-capacity neighbour lists with a Verlet
skin (:mod:`~jaxbreak.broadphase.neighbors`) and the compacted pair and wall lists built on
them (:mod:`~jaxbreak.broadphase.contact_lists`).  Sized on the host, refreshed under jit,
sticky overflow bits, grown by the runner."""
