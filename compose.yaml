# bimloc on PostgreSQL with two replicas behind a load balancer (docs/deploy.md):
#
#   BIMLOC_ADMIN_TOKEN=change-me BIMLOC_CLIENT_TOKEN=reader docker compose up --build
#   curl -s http://127.0.0.1:8080/healthz
#
# Every replica serves every project; a keyframe import's archive is stored in PostgreSQL with its
# job, either replica may run it, and if the one running it dies the other takes the job back
# within a lease and runs it again from the stored archive.
name: bimloc
services:
  db:
    image: postgres:15
    environment:
      POSTGRES_USER: bimloc
      POSTGRES_PASSWORD: ${BIMLOC_DB_PASSWORD:-bimloc}
      POSTGRES_DB: bimloc
    volumes:
      - db-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "bimloc", "-d", "bimloc"]
      interval: 5s
      timeout: 5s
      retries: 12

  bimloc-1: &replica
    build: .
    image: bimloc
    depends_on:
      db:
        condition: service_healthy
    environment:
      BIMLOC_DB: postgres://bimloc:${BIMLOC_DB_PASSWORD:-bimloc}@db:5432/bimloc
      BIMLOC_ADMIN_TOKEN: ${BIMLOC_ADMIN_TOKEN:?set BIMLOC_ADMIN_TOKEN}
      BIMLOC_CLIENT_TOKEN: ${BIMLOC_CLIENT_TOKEN:-}
      BIMLOC_JOB_LEASE_SECS: "30"
    volumes:
      # Uploaded archives are unpacked here while they are imported (nothing else is kept).
      - work-1:/data
  bimloc-2:
    <<: *replica
    volumes:
      - work-2:/data

  lb:
    image: nginx:1.27
    depends_on: [bimloc-1, bimloc-2]
    ports:
      - "127.0.0.1:8080:8080"
    volumes:
      - ./deploy/nginx.conf:/etc/nginx/nginx.conf:ro

volumes:
  db-data:
  work-1:
  work-2:
