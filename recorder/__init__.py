"""The recorder process (the lab's data logger): every record of a run into one MCAP file."""
