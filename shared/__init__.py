"""The runtime every ptp service uses: codec, buses, runner, service table, launcher."""
