-- rig central store, schema version 2: stations are authenticated. Each station pushes as
-- a database role of its own, mapped to its station name in station_roles; the push
-- function refuses a run or a stations row of any other station (a second station
-- configured with the same name cannot overwrite the first one's runs). The store's
-- owner (who runs `rig records migrate`) may still push for any station. Add a station:
--     CREATE ROLE eol_1 LOGIN PASSWORD '…';            -- as a role that may create roles
--     SELECT rig_add_station('eol_1', 'eol-1');         -- as the store's owner
-- The push's body is rig_push_run_unchecked (version 1's rig_push_run): a later migration
-- that changes what a push writes replaces that one, never this check.

DO $$
BEGIN
    IF NOT EXISTS (SELECT FROM pg_roles WHERE rolname = 'rig_station') THEN
        CREATE ROLE rig_station NOLOGIN;  -- what every station's role is granted
    END IF;
END
$$;

CREATE TABLE station_roles (
    role      name PRIMARY KEY,             -- the database role the station logs in as
    station   text NOT NULL UNIQUE,         -- its [station] name, as its runs carry it
    added_at  timestamptz NOT NULL DEFAULT now(),
    added_by  name NOT NULL DEFAULT session_user
);

ALTER FUNCTION rig_push_run(jsonb) RENAME TO rig_push_run_unchecked;
REVOKE ALL ON FUNCTION rig_push_run_unchecked(jsonb) FROM PUBLIC;

-- The push a station calls: checked against the role it logged in as (session_user; in a
-- security-definer function current_user is the owner's), then done with the owner's rights.
CREATE FUNCTION rig_push_run(p jsonb) RETURNS text
LANGUAGE plpgsql SECURITY DEFINER SET search_path = pg_catalog, public AS $$
DECLARE
    mine text;
    claimed text := coalesce(p -> 'run' ->> 'station', p -> 'station' ->> 'name');
BEGIN
    SELECT station INTO mine FROM station_roles WHERE role = session_user;
    IF mine IS NULL THEN
        IF pg_has_role(session_user, (SELECT relowner FROM pg_class
                                       WHERE oid = 'public.runs'::regclass), 'MEMBER') THEN
            RETURN rig_push_run_unchecked(p);  -- the store's owner: any station's
        END IF;
        RAISE EXCEPTION 'database role % is not a station of this store: add it with '
                        'SELECT rig_add_station(''%'', ''<station name>'')',
                        session_user, session_user
            USING ERRCODE = 'insufficient_privilege';
    END IF;
    IF p -> 'station' ->> 'name' IS DISTINCT FROM mine
       OR p -> 'run' ->> 'station' IS DISTINCT FROM mine THEN
        RAISE EXCEPTION 'database role % pushes for station %, not for station %: refused',
                        session_user, mine, claimed
            USING ERRCODE = 'insufficient_privilege';
    END IF;
    RETURN rig_push_run_unchecked(p);
END
$$;
REVOKE ALL ON FUNCTION rig_push_run(jsonb) FROM PUBLIC;
GRANT EXECUTE ON FUNCTION rig_push_run(jsonb) TO rig_station;

-- Map a login role to its station and let it push (run by the store's owner).
CREATE FUNCTION rig_add_station(role_name name, station_name text) RETURNS void
LANGUAGE plpgsql AS $$
BEGIN
    INSERT INTO station_roles (role, station) VALUES (role_name, station_name);
    EXECUTE format('GRANT rig_station TO %I', role_name);
END
$$;
REVOKE ALL ON FUNCTION rig_add_station(name, text) FROM PUBLIC;

-- a station reads the line (rig runs list --central) and writes only through the push
REVOKE INSERT, UPDATE, DELETE, TRUNCATE ON stations, probes, runs, steps, measurements,
    coefficients, station_roles FROM PUBLIC;
GRANT SELECT ON stations, probes, runs, steps, measurements, coefficients, station_roles,
    rig_schema TO rig_station;
ALTER DEFAULT PRIVILEGES GRANT SELECT ON TABLES TO rig_station;
