"""``rig users``: the station's accounts (rig.people) — add, list, disable, a new
credential, personal API tokens. A credential is asked for twice on a terminal (not shown),
or read as one line from standard input when that is not a terminal; it is stored as an
argon2id hash only. Once the station has an admin, every change takes an admin's own
credential (``--by``, asked for first; rig.people.admin) — or, for one's own credential
and tokens, one's own."""

from __future__ import annotations

import getpass
import sys
import time
from pathlib import Path

import typer
from rich import box
from rich.table import Table

from rig.cli.common import (
    JSON_OPTION,
    STATION_OPTION,
    cell,
    command_group,
    console,
    exits_on_error,
    load_station,
    print_json,
    say,
    text,
)
from rig.errors import BadInput
from rig.people import ROLES, AccountStore, account_store, accounts_path, admin
from rig.people.accounts import check_id, check_roles
from rig.people.tokens import PersonalTokens

app = command_group("The station's accounts: who signs in at the page, with which roles, "
                    "and who signs releases.")
tokens_app = command_group("Personal API tokens: an account's own token for a script or a "
                           "tool (the API's Bearer, or a signature's credential), shown once.")
app.add_typer(tokens_app, name="token")


def read_credential(prompt: str, confirm: bool = False) -> str:
    """A credential: typed twice without echo on a terminal (``confirm``), else the next
    line of standard input (a badge reader's or a script's)."""
    if not sys.stdin.isatty():
        line = sys.stdin.readline()
        if not line:
            raise BadInput(f"{prompt}: standard input is empty (expected one line)")
        return line.rstrip("\r\n")
    first = getpass.getpass(f"{prompt}: ")
    if confirm and getpass.getpass(f"{prompt} again: ") != first:
        raise BadInput(f"{prompt}: the two entries differ")
    return first


ROLE_OPTION = typer.Option(
    ..., "--role", help=f"One of {', '.join(ROLES)}; repeat it for more than one.")
BY_OPTION = typer.Option(
    None, "--by", help="Your account (an admin's; or the account itself for its own "
    "credential and tokens): its credential or personal token is asked for first. Not "
    "asked for while the station has no admin.")


def authorized(store: AccountStore, by: str | None, act: str, target: str | None = None
               ) -> None:
    """Refuse ``act`` unless ``--by`` proves an account that may do it (once the station
    has an admin: before, nobody is asked); its secret is the first thing read."""
    if not admin.needs_admin(store):
        return
    if by is None:
        raise BadInput("--by: this station has an admin, so managing its accounts takes an "
                       "admin's credential (--by ADMIN; for your own credential or tokens, "
                       "--by YOURSELF)")
    admin.authorize(store, by, read_credential(f"credential of {by}"), act, target)


@app.command("add")
def add(
    account: str = typer.Argument(..., help="The user name (its account id: never reused)."),
    role: list[str] = ROLE_OPTION,
    name: str = typer.Option(None, "--name", help="The name records and certificates show "
                             "(default: the user name)."),
    badge: str = typer.Option(None, "--badge", help="The id its badge scans as."),
    by: str = BY_OPTION,
    station: Path = STATION_OPTION,
    as_json: bool = JSON_OPTION,
) -> None:
    """Add an account with its roles and credential (a PIN or a password of 4 … 128
    characters). The station's first account must be an admin."""
    config = load_station(station)
    with exits_on_error():
        store = account_store(config)
        check_id(account)
        roles = check_roles(role)  # before any credential is asked for
        admin.first_admin(store, roles)
        authorized(store, by, "add")
        credential = read_credential(f"credential for {account}", confirm=True)
        added = store.add(account, credential, roles, name=name, badge=badge)
    if as_json:
        print_json(added.to_dict())
        return
    say("[green]added[/] {} ({}): {} · accounts {}", added.id, added.name,
        ", ".join(added.roles), accounts_path(config), soft_wrap=True)


@app.command("list")
def list_users(station: Path = STATION_OPTION, as_json: bool = JSON_OPTION) -> None:
    """The accounts: roles, badge, state (active, locked, disabled) and last sign-in
    (never their credentials)."""
    config = load_station(station)
    with exits_on_error():
        accounts = account_store(config).list()
    now = time.time()
    if as_json:
        print_json([a.to_dict(now) for a in accounts])
        return
    if not accounts:
        say("no accounts in {}: add the first one, an admin, with rig users add NAME --role "
            "admin", accounts_path(config), soft_wrap=True)
        return
    table = Table(title=text("accounts in {}", accounts_path(config)), title_justify="left",
                  box=box.SIMPLE_HEAD, pad_edge=False)
    for column in ("account", "name", "roles", "badge", "state", "last sign-in"):
        table.add_column(column)
    for a in accounts:
        table.add_row(cell(a.id), cell(a.name), cell(", ".join(a.roles)), cell(a.badge or "—"),
                      cell(a.state(now)), cell(a.last_sign_in or "never"))
    console.print(table)
    if not any(a.has("admin") and not a.disabled for a in accounts):
        say("[yellow]no admin account: anyone at this PC manages the accounts until one is "
            "added (rig users add NAME --role admin)[/]", soft_wrap=True)


@app.command("disable")
def disable(account: str = typer.Argument(...), by: str = BY_OPTION,
            station: Path = STATION_OPTION) -> None:
    """Disable an account: it signs in no more (its sessions and tokens end); the records
    that name it keep its id. The last admin stays."""
    config = load_station(station)
    with exits_on_error():
        store = account_store(config)
        aid = check_id(account)
        if store.get(aid) is None:
            raise BadInput(f"no account {aid}")
        admin.keeps_an_admin(store, aid)
        authorized(store, by, "disable", aid)
        done = store.disable(aid)
    say("[yellow]disabled[/] {} ({})", done.id, done.name)


@app.command("passwd")
def passwd(account: str = typer.Argument(...), by: str = BY_OPTION,
           station: Path = STATION_OPTION) -> None:
    """Give an account a new credential (and unlock it after too many wrong ones): an
    admin for anyone, or the account itself with its current credential."""
    config = load_station(station)
    with exits_on_error():
        store = account_store(config)
        aid = check_id(account)
        if store.get(aid) is None:
            raise BadInput(f"no account {aid}")
        authorized(store, by, "passwd", aid)
        done = store.passwd(aid, read_credential(f"new credential for {aid}", confirm=True))
    say("[green]new credential[/] for {} ({})", done.id, done.name)


@tokens_app.command("add")
def token_add(
    account: str = typer.Argument(..., help="The account the token acts for."),
    label: str = typer.Option(..., "--label", help="What it is for (\"release script\")."),
    days: int = typer.Option(90, "--days", help="It expires after this many days."),
    by: str = BY_OPTION,
    station: Path = STATION_OPTION,
    as_json: bool = JSON_OPTION,
) -> None:
    """Issue a personal API token for an account: printed once, kept only as its SHA-256.
    It acts as that account, for the roles it holds."""
    config = load_station(station)
    with exits_on_error():
        store = account_store(config)
        aid = check_id(account)
        if store.get(aid) is None:
            raise BadInput(f"no account {aid}")
        authorized(store, by, "token", aid)
        kept, secret = PersonalTokens(store).issue(aid, label, days)
    if as_json:
        print_json({**kept.to_dict(time.time()), "token": secret})
        return
    say("[green]token {}[/] for {} ({}), expires {}; shown this once, keep it secret:",
        kept.id, kept.account, kept.label, kept.expires_at, soft_wrap=True)
    sys.stdout.write(secret + "\n")


@tokens_app.command("list")
def token_list(
    account: str = typer.Argument(None, help="Only this account's."),
    station: Path = STATION_OPTION,
    as_json: bool = JSON_OPTION,
) -> None:
    """The personal tokens: id, account, label, state, expiry, last use (never a token)."""
    config = load_station(station)
    with exits_on_error():
        found = PersonalTokens(account_store(config)).list(account)
    now = time.time()
    if as_json:
        print_json([t.to_dict(now) for t in found])
        return
    table = Table(box=box.SIMPLE_HEAD, pad_edge=False)
    for column in ("token", "account", "label", "state", "expires", "last used"):
        table.add_column(column)
    for t in found:
        table.add_row(cell(t.id), cell(t.account), cell(t.label), cell(t.state(now)),
                      cell(t.expires_at), cell(t.last_used_at or "never"))
    console.print(table)


@tokens_app.command("revoke")
def token_revoke(
    token_id: str = typer.Argument(..., help="The token's id (rig users token list)."),
    by: str = BY_OPTION,
    station: Path = STATION_OPTION,
) -> None:
    """Revoke a personal token: it authenticates nothing from now on."""
    config = load_station(station)
    with exits_on_error():
        store = account_store(config)
        tokens = PersonalTokens(store)
        found = tokens.get(token_id)
        if found is None:
            raise BadInput(f"no token {token_id}")
        authorized(store, by, "token", found.account)
        done = tokens.revoke(token_id)
    say("[yellow]revoked[/] token {} of {} ({})", done.id, done.account, done.label)
