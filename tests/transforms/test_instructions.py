"""parse_instruction: a table of robosuite, Meta-World and LIBERO instructions and paraphrases."""
from __future__ import annotations

import pytest

from talker_rl.tools import parse_instruction

TABLE = [
    # paper example and paraphrases
    ("put the white mug on the left plate", ["white mug", "left plate"]),
    ("Place the white mug onto the left plate.", ["white mug", "left plate"]),
    ("move the white mug to the left plate", ["white mug", "left plate"]),
    ("set the white mug on top of the left plate", ["white mug", "left plate"]),
    ("please put the white mug on the left plate", ["white mug", "left plate"]),
    ("pick up the white mug and place it on the left plate", ["white mug", "left plate"]),
    ("pick the white mug up, then put it on the left plate", ["white mug", "left plate"]),
    # robosuite
    ("lift the cube", ["cube"]),
    ("pick up the red cube", ["red cube"]),
    ("lift the red cube off the table", ["red cube", "table"]),
    ("stack the red cube on the green cube", ["red cube", "green cube"]),
    ("stack the red block on top of the green block", ["red block", "green block"]),
    ("pick up the can and place it in the bin", ["can", "bin"]),
    ("put the can into its bin", ["can", "bin"]),
    ("put the round nut on the round peg", ["round nut", "round peg"]),
    ("fit the square nut onto the square peg", ["square nut", "square peg"]),
    ("open the door", ["door"]),
    ("wipe the table", ["table"]),
    ("wipe the table with the sponge", ["table", "sponge"]),
    ("lift the pot with both arms", ["pot"]),
    ("hand over the hammer", ["hammer"]),
    ("insert the peg into the hole", ["peg", "hole"]),
    ("pick up the milk carton and drop it into the bin", ["milk carton", "bin"]),
    ("grasp the bread and place it in its bin", ["bread", "bin"]),
    # Meta-World
    ("reach the goal", ["goal"]),
    ("push the puck to the goal", ["puck", "goal"]),
    ("pick and place the puck at the goal", ["puck", "goal"]),
    ("pick-and-place the puck onto the goal", ["puck", "goal"]),
    ("open the drawer", ["drawer"]),
    ("close the drawer", ["drawer"]),
    ("open the window", ["window"]),
    ("close the window", ["window"]),
    ("press the button", ["button"]),
    ("press the button on the wall", ["button", "wall"]),
    ("turn on the faucet", ["faucet"]),
    ("turn the faucet to the left", ["faucet"]),
    ("turn the faucet on", ["faucet"]),
    ("rotate the dial clockwise", ["dial"]),
    ("hammer the nail", ["nail"]),
    ("unplug the peg from the socket", ["peg", "socket"]),
    ("pull the lever down", ["lever"]),
    ("sweep the puck into the hole", ["puck", "hole"]),
    ("slide the plate into the cabinet", ["plate", "cabinet"]),
    ("push the mug back", ["mug"]),
    ("place the mug under the coffee machine", ["mug", "coffee machine"]),
    ("dunk the basketball into the hoop", ["basketball", "hoop"]),
    ("put the stick in the thermos", ["stick", "thermos"]),
    ("pick up the puck and put it in the bin", ["puck", "bin"]),
    # LIBERO spatial
    ("pick up the black bowl between the plate and the ramekin and place it on the plate",
     ["black bowl", "plate", "ramekin"]),
    ("pick up the black bowl next to the ramekin and place it on the plate",
     ["black bowl", "plate", "ramekin"]),
    ("pick up the black bowl from table center and place it on the plate",
     ["black bowl", "plate", "table center"]),
    ("pick up the black bowl on the cookie box and place it on the plate",
     ["black bowl", "plate", "cookie box"]),
    ("pick up the black bowl in the top drawer of the wooden cabinet and place it on the plate",
     ["black bowl", "plate", "top drawer", "wooden cabinet"]),
    ("pick up the black bowl on the wooden cabinet and place it on the plate",
     ["black bowl", "plate", "wooden cabinet"]),
    # LIBERO object
    ("pick up the alphabet soup and place it in the basket", ["alphabet soup", "basket"]),
    ("pick up the cream cheese and place it in the basket", ["cream cheese", "basket"]),
    ("pick up the bbq sauce and place it in the basket", ["bbq sauce", "basket"]),
    ("pick up the orange juice and place it in the basket", ["orange juice", "basket"]),
    # LIBERO goal
    ("open the middle drawer of the cabinet", ["middle drawer", "cabinet"]),
    ("put the bowl on the stove", ["bowl", "stove"]),
    ("put the wine bottle on top of the cabinet", ["wine bottle", "cabinet"]),
    ("open the top drawer and put the bowl inside", ["bowl", "top drawer"]),
    ("put the bowl on top of the cabinet", ["bowl", "cabinet"]),
    ("push the plate to the front of the stove", ["plate", "stove"]),
    ("put the cream cheese in the bowl", ["cream cheese", "bowl"]),
    ("turn on the stove", ["stove"]),
    ("put the bowl on the plate", ["bowl", "plate"]),
    ("put the wine bottle on the wine rack", ["wine bottle", "wine rack"]),
    # LIBERO 10 (long)
    ("put both the alphabet soup and the tomato sauce in the basket",
     ["alphabet soup", "tomato sauce", "basket"]),
    ("put both the cream cheese box and the butter in the basket",
     ["cream cheese box", "butter", "basket"]),
    ("turn on the stove and put the moka pot on it", ["moka pot", "stove"]),
    ("put the black bowl in the bottom drawer of the cabinet and close it",
     ["black bowl", "bottom drawer", "cabinet"]),
    ("put the white mug on the left plate and put the yellow and white mug on the right plate",
     ["white mug", "yellow and white mug", "left plate", "right plate"]),
    ("pick up the book and place it in the back compartment of the caddy",
     ["book", "back compartment", "caddy"]),
    ("put the white mug on the plate and put the chocolate pudding to the right of the plate",
     ["white mug", "chocolate pudding", "plate"]),
    # relations and paraphrases
    ("put the bowl between the plate and the mug", ["bowl", "plate", "mug"]),
    ("place the spoon next to the bowl", ["spoon", "bowl"]),
    ("put the can in front of the box", ["can", "box"]),
    ("put the apple behind the bowl", ["apple", "bowl"]),
    ("move the cube to the left of the plate", ["cube", "plate"]),
    ("move the cube to the right of the plate", ["cube", "plate"]),
    ("slide the block to the left", ["block"]),
    ("move the cup from the table to the shelf", ["cup", "shelf", "table"]),
    ("take the mug out of the microwave", ["mug", "microwave"]),
    ("drop the ball into the basket", ["ball", "basket"]),
    ("put the bottle of wine in the fridge", ["bottle of wine", "fridge"]),
    ("Could you place the green apple beside the red bowl?", ["green apple", "red bowl"]),
    ("grab the blue cup and then put it onto the saucer", ["blue cup", "saucer"]),
    ("carry the tray to the table", ["tray", "table"]),
    ("close the microwave door", ["microwave door"]),
    ("frobnicate the widget", ["widget"]),
    # the manipulated object in a later clause: the operated one is its destination
    ("open the microwave and put the bowl inside", ["bowl", "microwave"]),
    ("open the drawer and put the bowl in it", ["bowl", "drawer"]),
    ("turn on the faucet and put the cup under it", ["cup", "faucet"]),
    ("open the top drawer of the cabinet and put the bowl inside", ["bowl", "top drawer", "cabinet"]),
    ("open the microwave and put the bowl on the plate", ["bowl", "plate", "microwave"]),
    ("open the drawer, then pick up the cube", ["cube", "drawer"]),
    # repeated names told apart by spatial qualifiers
    ("pick up the black bowl at the front and place it on the black bowl in the middle",
     ["black bowl at the front", "black bowl in the middle"]),
    ("pick up the bowl on the left and put it in the bowl on the right",
     ["bowl on the left", "bowl on the right"]),
    ("stack the red block on the left on the red block on the right",
     ["red block on the left", "red block on the right"]),
    # a qualifier alone (no repeated name) does not change the query
    ("pick up the black bowl on the left and place it on the plate", ["black bowl", "plate"]),
]


MULTI_CLAUSE_AND_REPEATED = TABLE[-10:]


@pytest.mark.parametrize("text, want", MULTI_CLAUSE_AND_REPEATED)
def test_later_clause_targets_and_repeated_names(text, want):
    assert parse_instruction(text) == want


def test_table_size():
    assert len(TABLE) >= 60


def test_exact_match_rate():
    failures = [(text, parse_instruction(text), want) for text, want in TABLE
                if parse_instruction(text) != want]
    rate = 1 - len(failures) / len(TABLE)
    assert rate >= 0.95, f"{rate:.1%} exact match; failures: {failures}"


@pytest.mark.parametrize("text", ["", "   ", "...", "stop", "go left"])
def test_unparseable_raises_naming_the_text(text):
    with pytest.raises(ValueError, match="parse_instruction") as info:
        parse_instruction(text)
    assert repr(text) in str(info.value)


def test_non_string_raises():
    with pytest.raises(TypeError, match="must be a str"):
        parse_instruction(None)


def test_returns_fresh_list():
    first = parse_instruction("pick up the red cube")
    first.append("x")
    assert parse_instruction("pick up the red cube") == ["red cube"]
