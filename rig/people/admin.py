"""Who manages the station's accounts: an admin. Once the station has an enabled admin
account, adding, disabling and giving credentials or tokens to accounts takes an admin's
own credential (or personal token) — or, for one's own credential and tokens, one's own.
The first account of a station is made without one, and must then be an admin: someone
has to hold the keys (a station whose accounts predate admins gets its admin the same
way). The last enabled admin is never disabled."""

from __future__ import annotations

from rig.errors import BadInput
from rig.people.accounts import Account, AccountStore, SignInRefused
from rig.people.signature import authenticate

SELF_SERVICE = ("passwd", "token")  # what an account may do to itself


def needs_admin(accounts: AccountStore) -> bool:
    """Whether managing accounts takes an admin's credential (there is an admin)."""
    return bool(accounts.admins())


def authorize(accounts: AccountStore, login: str, secret: str, act: str,
              target: str | None = None) -> Account:
    """The account that may do ``act`` (add, disable, passwd, token) to ``target``: an
    admin, or ``target`` itself for its own credential and tokens (``SELF_SERVICE``);
    ``SignInRefused`` for a wrong credential, ``BadInput`` for an account that may not."""
    account, _ = authenticate(accounts, login, secret)
    if account.has("admin") or (act in SELF_SERVICE and target == account.id):
        return account
    what = "accounts" if act not in SELF_SERVICE else f"another account's {act}"
    raise SignInRefused(f"{account.name} ({account.id}) is not an admin: only an admin "
                        f"manages {what}")


def first_admin(accounts: AccountStore, roles: tuple[str, ...]) -> None:
    """While the station has no enabled admin (its first account, or accounts made before
    admins meant anything), the account added must be one: then it manages the others."""
    if not accounts.admins() and "admin" not in roles:
        raise BadInput("the station has no admin yet: its first account must be an admin "
                       "(--role admin, with any other roles it needs); from then on an "
                       "admin's credential manages the accounts")


def keeps_an_admin(accounts: AccountStore, account_id: str) -> None:
    """Refuse to disable the last enabled admin (nobody could manage accounts then)."""
    admins = accounts.admins()
    if [a.id for a in admins] == [account_id]:
        raise BadInput(f"{account_id} is the station's last admin: add another admin "
                       "before disabling it")
