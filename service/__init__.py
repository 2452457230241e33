"""The service edge: command line, zenoh plan-and-execute, streaming loop, rerun recording
and the journal."""
