-- rig central store, schema version 1: the line's stations, probes, runs, steps,
-- measurements and coefficients. Applied by `rig records migrate` in one transaction;
-- the version row in rig_schema is written by the migration runner. See the README,
-- "The central store", for what each table holds and example queries.

CREATE TABLE stations (
    name           text PRIMARY KEY,
    host           text,
    rig_version    text,
    software       jsonb NOT NULL DEFAULT '{}',   -- rig, Python and the protocol stacks
    qualification  jsonb,                          -- the qualification in force, if any
    first_seen_at  timestamptz NOT NULL DEFAULT now(),
    last_seen_at   timestamptz NOT NULL DEFAULT now()
);

CREATE TABLE probes (
    serial         text PRIMARY KEY CHECK (serial ~ '^PR-[0-9]{6}$'),
    firmware       text,
    device_name    text,
    first_seen_at  timestamptz NOT NULL,           -- the start of its earliest run here
    last_seen_at   timestamptz NOT NULL,           -- the start of its latest run here
    last_station   text REFERENCES stations (name)
);

CREATE TABLE runs (
    run_id          text PRIMARY KEY,
    revision        integer NOT NULL,              -- the station's save count: newer wins
    station         text NOT NULL REFERENCES stations (name),
    path            text,                          -- its directory under the station's records
    host            text,
    serial          text REFERENCES probes (serial),
    procedure       text NOT NULL,
    status          text NOT NULL,
    parent_run      text,
    operator        text,
    started_at      timestamptz NOT NULL,
    ended_at        timestamptz,
    cycle_time_s    double precision,
    max_inc_err_deg double precision,
    max_tf_err_deg  double precision,
    max_az_err_deg  double precision,
    coefficients_written boolean NOT NULL DEFAULT false,
    coefficients_crc bigint,
    error_type      text,
    error_message   text,
    versions        jsonb,
    record          jsonb NOT NULL,                -- run.json as the station has it
    synced_at       timestamptz NOT NULL DEFAULT now()
);
CREATE INDEX runs_serial_started ON runs (serial, started_at);
CREATE INDEX runs_station_started ON runs (station, started_at);
CREATE INDEX runs_started ON runs (started_at);

CREATE TABLE steps (
    run_id        text NOT NULL REFERENCES runs (run_id) ON DELETE CASCADE,
    position      integer NOT NULL,                -- 0, 1, … in the order they ran
    name          text NOT NULL,
    status        text NOT NULL,
    started_at    timestamptz,
    ended_at      timestamptz,
    duration_s    double precision,                -- stand time
    error_type    text,
    error_message text,
    PRIMARY KEY (run_id, position)
);

CREATE TABLE measurements (
    run_id        text NOT NULL,
    step_position integer NOT NULL,
    position      integer NOT NULL,
    step          text NOT NULL,
    name          text NOT NULL,
    value         double precision,                -- a number, or else:
    value_text    text,                            -- what it was (text, true/false)
    unit          text,
    low           double precision,
    high          double precision,
    outcome       text NOT NULL,                   -- pass, fail or info
    PRIMARY KEY (run_id, step_position, position),
    FOREIGN KEY (run_id, step_position) REFERENCES steps (run_id, position) ON DELETE CASCADE
);
CREATE INDEX measurements_name ON measurements (name, outcome);

CREATE TABLE coefficients (
    run_id         text PRIMARY KEY REFERENCES runs (run_id) ON DELETE CASCADE,
    serial         text REFERENCES probes (serial),
    method         text,
    acc_matrix     double precision[] NOT NULL CHECK (cardinality(acc_matrix) = 9),  -- S, rows
    acc_bias       double precision[] NOT NULL CHECK (cardinality(acc_bias) = 3),    -- counts
    mag_matrix     double precision[] NOT NULL CHECK (cardinality(mag_matrix) = 9),
    mag_bias       double precision[] NOT NULL CHECK (cardinality(mag_bias) = 3),
    dip_deg        double precision,
    total_field_ut double precision,
    written        boolean NOT NULL,               -- this run wrote them to the EEPROM
    eeprom_crc     bigint,                         -- the CRC of the block it wrote
    document       jsonb NOT NULL                  -- coefficients.json as filed
);
CREATE INDEX coefficients_serial ON coefficients (serial);

-- One run, as a station pushes it: the station row, the probe row, the run with its steps,
-- measurements and coefficients, all or nothing. Idempotent: a push of a revision the
-- store already has changes nothing ('unchanged'); an older one never overwrites a newer.
-- A run id that belongs to another station is refused (never overwritten).
CREATE FUNCTION rig_push_run(p jsonb) RETURNS text LANGUAGE plpgsql AS $$
DECLARE
    r jsonb := p -> 'run';
    pushed boolean;
    owner text;
BEGIN
    INSERT INTO stations AS s (name, host, rig_version, software, qualification)
    SELECT x.name, x.host, x.rig_version, coalesce(x.software, '{}'), x.qualification
      FROM jsonb_to_record(p -> 'station')
        AS x (name text, host text, rig_version text, software jsonb, qualification jsonb)
    ON CONFLICT (name) DO UPDATE
       SET host = EXCLUDED.host, rig_version = EXCLUDED.rig_version,
           software = EXCLUDED.software, qualification = EXCLUDED.qualification,
           last_seen_at = now();

    IF jsonb_typeof(p -> 'probe') = 'object' THEN
        INSERT INTO probes AS pr
        SELECT (jsonb_populate_record(NULL::probes, p -> 'probe')).*
        ON CONFLICT (serial) DO UPDATE
           SET firmware = CASE WHEN EXCLUDED.last_seen_at >= pr.last_seen_at
                               THEN coalesce(EXCLUDED.firmware, pr.firmware) ELSE pr.firmware END,
               device_name = CASE WHEN EXCLUDED.last_seen_at >= pr.last_seen_at
                               THEN coalesce(EXCLUDED.device_name, pr.device_name)
                               ELSE pr.device_name END,
               last_station = CASE WHEN EXCLUDED.last_seen_at >= pr.last_seen_at
                               THEN EXCLUDED.last_station ELSE pr.last_station END,
               first_seen_at = least(pr.first_seen_at, EXCLUDED.first_seen_at),
               last_seen_at = greatest(pr.last_seen_at, EXCLUDED.last_seen_at);
    END IF;

    INSERT INTO runs AS cur
    SELECT (jsonb_populate_record(NULL::runs,
                r || jsonb_build_object('record', p -> 'record', 'synced_at', now()))).*
    ON CONFLICT (run_id) DO UPDATE
       SET revision = EXCLUDED.revision, path = EXCLUDED.path, host = EXCLUDED.host,
           serial = EXCLUDED.serial, procedure = EXCLUDED.procedure, status = EXCLUDED.status,
           parent_run = EXCLUDED.parent_run, operator = EXCLUDED.operator,
           started_at = EXCLUDED.started_at, ended_at = EXCLUDED.ended_at,
           cycle_time_s = EXCLUDED.cycle_time_s, max_inc_err_deg = EXCLUDED.max_inc_err_deg,
           max_tf_err_deg = EXCLUDED.max_tf_err_deg, max_az_err_deg = EXCLUDED.max_az_err_deg,
           coefficients_written = EXCLUDED.coefficients_written,
           coefficients_crc = EXCLUDED.coefficients_crc, error_type = EXCLUDED.error_type,
           error_message = EXCLUDED.error_message, versions = EXCLUDED.versions,
           record = EXCLUDED.record, synced_at = EXCLUDED.synced_at
     WHERE cur.station = EXCLUDED.station AND cur.revision < EXCLUDED.revision
    RETURNING (xmax = 0) INTO pushed;

    IF pushed IS NULL THEN  -- not written: the store has this revision or a newer one, or
        SELECT station INTO owner FROM runs WHERE run_id = r ->> 'run_id';
        IF owner IS DISTINCT FROM r ->> 'station' THEN  -- the run id is another station's
            RAISE EXCEPTION 'run % is in the central store as a run of station %, not %',
                r ->> 'run_id', owner, r ->> 'station'
                USING ERRCODE = 'unique_violation';
        END IF;
        RETURN 'unchanged';
    END IF;

    IF NOT pushed THEN  -- a newer revision of a run the store had: its parts are replaced
        DELETE FROM steps WHERE run_id = r ->> 'run_id';
        DELETE FROM coefficients WHERE run_id = r ->> 'run_id';
    END IF;
    INSERT INTO steps SELECT * FROM jsonb_populate_recordset(NULL::steps, p -> 'steps');
    INSERT INTO measurements
    SELECT * FROM jsonb_populate_recordset(NULL::measurements, p -> 'measurements');
    IF jsonb_typeof(p -> 'coefficients') = 'object' THEN
        INSERT INTO coefficients
        SELECT (jsonb_populate_record(NULL::coefficients, p -> 'coefficients')).*;
    END IF;
    RETURN CASE WHEN pushed THEN 'inserted' ELSE 'updated' END;
END
$$;
