"""freecloth preprocessing: a staged, content-addressed DAG from captures to Parquet point shards."""
