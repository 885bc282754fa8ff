#!/usr/bin/env bash
# Starts a PostgreSQL server on 127.0.0.1 (Debian's package, installed if missing) with a role
# and a database for tests/test_study.py, and prints the URL the test reads from
# TEST_POSTGRES_URL. Prints nothing and fails if it cannot, so that CI says so.
set -euo pipefail
if ! command -v pg_lsclusters >/dev/null; then
  apt-get update -qq >&2 && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq postgresql >&2
fi
read -r version cluster _ < <(pg_lsclusters -h | head -1)
pg_ctlcluster "$version" "$cluster" start >&2 || true      # already running is fine
for _ in $(seq 30); do pg_isready -q -h 127.0.0.1 && break; sleep 1; done
as_postgres() { su postgres -c "$1" >&2; }
as_postgres "psql -q -tc \"SELECT 1 FROM pg_roles WHERE rolname='optuna'\" | grep -q 1 || psql -q -c \"CREATE ROLE optuna LOGIN PASSWORD 'optuna'\""
as_postgres "psql -q -tc \"SELECT 1 FROM pg_database WHERE datname='optuna_test'\" | grep -q 1 || createdb -O optuna optuna_test"
echo "postgresql://optuna:optuna@127.0.0.1/optuna_test"
