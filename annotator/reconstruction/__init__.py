"""The recordings in 3-D: the joint reconstruction (``reconstruct``, a stage), its model (``model``), poses against
it (``poses``) and which places the reference's views show (``coverage``, a stage)."""
